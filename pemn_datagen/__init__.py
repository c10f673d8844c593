"""pemn-datagen: diverse, labeled multi-agent narrow-road interaction data (PeMN)."""

import os as _os

# numba's OpenMP workers spin while waiting by default; on a 2-core machine shared with
# torch or another process that steals a whole core (small batches ran 3x slower).
# Passive waiting must be chosen before the OpenMP runtime starts.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# torch's own thread count is set where work starts (training.threads, build workers), but
# the OpenMP runtime's start-up count still changes its float results: the level-6 ego
# trained to two different checkpoints with OMP_NUM_THREADS=1 (as scripts/*.sh export) and
# unset (Table 1 success 0.85 and 0.88). Default it, so a plain command gives the scripts'.
_os.environ.setdefault("OMP_NUM_THREADS", "1")

__version__ = "0.1.0"
