import os
import sys
import tempfile
from pathlib import Path

# Prefect must never write ~/.prefect, and tests share one temporary server per session.
_HOME = Path(tempfile.mkdtemp(prefix="reefmap-test-prefect-"))
os.environ.setdefault("REEFMAP_PREFECT_HOME", str(_HOME))
os.environ["PREFECT_HOME"] = os.environ["REEFMAP_PREFECT_HOME"]
sys.path.insert(0, str(Path(__file__).parent))
ROOT = Path(__file__).resolve().parents[1]
