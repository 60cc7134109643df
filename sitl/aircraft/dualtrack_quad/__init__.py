"""The dualtrack_quad JSBSim aircraft (a package only so that its XML is installed with it)."""
