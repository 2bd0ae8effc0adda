"""tactilab.app."""
