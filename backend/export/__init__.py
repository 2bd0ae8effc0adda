"""tactilab.backend.export: recorded datasets in other ecosystems' formats.

- :mod:`.lerobot` — LeRobot dataset v3.0 (parquet at ``fps``, cameras as AV1 / H.264 video or PNG, ``meta/``).

Nothing is imported here, so importing the package stays light.
"""
