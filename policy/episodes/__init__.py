"""Recorded episodes on disk: the zarr layout, writer, reader and crash recovery.

Both the recorder (backend) and the training data (policy.data) use it; nothing here
imports torch or the database."""
