"""tactilab.backend.storage: the metadata database (SQLAlchemy engine, sessions, ORM models).

Episodes themselves (zarr) live in :mod:`tactilab.policy.episodes`."""
