"""tactilab.robot.sim.sensors."""
