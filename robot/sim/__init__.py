"""tactilab.robot.sim."""
