"""mapdb: offline map packs and visual localization for GNSS-denied drones."""

import os as _os

# Idle OpenMP workers sleep instead of spinning: beside another busy process, spinning workers
# wait at every barrier for a descheduled thread (mapdb.threads). Set before torch, faiss or
# numpy load their runtimes; an explicit environment setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
