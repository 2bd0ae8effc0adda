"""tactilab.policy."""
