"""tactilab.backend.export: recorded datasets in other ecosystems' formats.

- :mod:`.lerobot` — LeRobot dataset v3.0 (parquet at f_ds, PNG images, ``meta/``).

Nothing is imported here, so importing the package stays light.
"""
