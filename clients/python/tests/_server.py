"""The server the tests run against: ``$HILT_SERVER`` with ``$HILT_TOKEN`` (what
.ci/python-client.sh passes, with its data directory as ``$HILT_DATA_DIR``), else a
``hilt serve`` started here on a temporary data directory and a free port (``$HILT_BIN``,
default the repository's target/release/hilt)."""

from __future__ import annotations

import atexit
import os
import re
import secrets
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Optional, Tuple

REPO = Path(__file__).resolve().parents[3]
_started: Optional[Tuple[str, str]] = None
_data_dir: Optional[str] = None


def server() -> Tuple[str, str]:
    """``(url, admin token)`` of the server under test."""
    global _started, _data_dir
    if os.environ.get("HILT_SERVER") and os.environ.get("HILT_TOKEN"):
        return os.environ["HILT_SERVER"], os.environ["HILT_TOKEN"]
    if _started is None:
        binary = os.environ.get("HILT_BIN", str(REPO / "target" / "release" / "hilt"))
        data = tempfile.mkdtemp(prefix="hilt-py-")
        token = "py-" + secrets.token_hex(16)
        log = os.path.join(data, "stdout")
        out = open(log, "w")
        env = dict(os.environ, HILT_ADMIN_TOKEN=token, RAYON_NUM_THREADS="1")
        proc = subprocess.Popen(
            [binary, "serve", "--data-dir", os.path.join(data, "db"), "--addr", "127.0.0.1:0"],
            stdout=out,
            stderr=subprocess.DEVNULL,
            env=env,
        )

        def stop() -> None:
            out.close()
            proc.terminate()
            proc.wait(10)
            shutil.rmtree(data, ignore_errors=True)

        atexit.register(stop)
        for _ in range(300):
            with open(log) as f:
                m = re.search(r"hilt listening on (\S+)", f.read())
            if m:
                _started = (m.group(1), token)
                _data_dir = os.path.join(data, "db")
                break
            if proc.poll() is not None:
                raise RuntimeError(f"hilt serve exited with {proc.returncode}")
            time.sleep(0.1)
        else:
            raise RuntimeError("hilt serve did not start")
    return _started


def data_dir() -> Optional[str]:
    """The server's ``--data-dir`` (its SQLite database is ``hilt.sqlite`` there), when
    known: ``$HILT_DATA_DIR`` for a server given from outside, else the one started here."""
    if os.environ.get("HILT_SERVER") and os.environ.get("HILT_TOKEN"):
        return os.environ.get("HILT_DATA_DIR") or None
    server()
    return _data_dir


def hilt_bin() -> str:
    return os.environ.get("HILT_BIN", str(REPO / "target" / "release" / "hilt"))
