"""Real hardware behind the work-cell interfaces: Franka Panda, GelSight Mini, Evetac, RealSense.

Each driver imports its vendor library only when it connects, so this package
imports on any machine; a missing package or device raises
:class:`~tactilab.robot.drivers.errors.DeviceUnavailable` with one line that
names the device, what to install and what to check.
"""
