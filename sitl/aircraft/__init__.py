"""JSBSim aircraft of the SITL (a package only so that its XML files are installed with it)."""
