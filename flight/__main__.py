"""`python -m flight`: the dualtrack flight process (flight/main.py)."""

from flight.main import run_and_exit

run_and_exit()
