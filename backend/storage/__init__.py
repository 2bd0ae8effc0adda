"""tactilab.backend.storage: episode store (zarr) and metadata database (SQLAlchemy)."""
