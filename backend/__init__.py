"""tactilab.backend."""
