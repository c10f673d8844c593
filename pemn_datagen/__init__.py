"""pemn-datagen: diverse, labeled multi-agent narrow-road interaction data (PeMN).

Importing the package leaves the process environment alone; the ``pemn-datagen`` command sets
``OMP_WAIT_POLICY=PASSIVE`` and ``OMP_NUM_THREADS=1`` for itself, and a Python program that
wants the command's results and speed sets both (in the shell, or in ``os.environ`` before it
imports torch or numba).
"""

__version__ = "0.1.0"
