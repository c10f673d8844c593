"""pemn-datagen: diverse, labeled multi-agent narrow-road interaction data (PeMN)."""

import os as _os

# numba's OpenMP workers spin while waiting by default; on a 2-core machine shared with
# torch or another process that steals a whole core (small batches ran 3x slower).
# Passive waiting must be chosen before the OpenMP runtime starts.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
