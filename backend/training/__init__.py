"""Training and export jobs as background processes, and the catalog of exported policies."""
