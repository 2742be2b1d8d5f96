import os

# As the CLI does (mrgpd.cli._quiet_openmp): passive OpenMP waits, set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
