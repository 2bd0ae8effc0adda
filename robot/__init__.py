"""tactilab.robot."""
