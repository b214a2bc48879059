"""Start worker ranks for the distributed tests (2 CPU processes, gloo): one launcher for all."""
from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Callable

import pytest
import torch

#: the most a 2-rank test may take on a loaded 2-core machine (process start-up dominates)
DEADLINE_S = 240


def run_ranks(worker: Callable, folder: Path, what: str, nprocs: int = 2) -> None:
    """Run ``worker(rank, nprocs, port, str(folder))`` in ``nprocs`` spawned processes on a free
    local port; fail the test with ``what`` if they take longer than :data:`DEADLINE_S`. A rank
    that raises fails the test with its traceback. The workers leave their results in ``folder``."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ranks = torch.multiprocessing.start_processes(worker, args=(nprocs, port, str(folder)), nprocs=nprocs,
                                                  join=False, start_method="spawn")
    deadline = time.monotonic() + DEADLINE_S
    try:
        while not ranks.join(timeout=1.0):  # raises with the traceback of a rank that failed
            if time.monotonic() > deadline:
                pytest.fail(f"{what} did not finish in {DEADLINE_S} s")
    finally:
        for p in ranks.processes:
            if p.is_alive():
                p.kill()
