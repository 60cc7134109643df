"""The command line (`dualtrack ...`): the roof, the only package that may import every layer."""
