"""Run-time settings shared across the package: torch's intra-op thread count."""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (``None``: leave as is), then restore the setting.

    ``torch_threads(1)`` serves stretches of small ops (the (T,)-sized steps of the LBG-VQ
    reduction, the (S, L)-sized ones of the prefilter, the median and the suppression, per-frame
    skinning beside the GL rasterizer): each op would wake torch's other threads for microseconds
    of work, which costs milliseconds once the machine is busy (the whole search ran 3-9x slower
    on two threads than on one on a shared 2-core machine; rendering ~10x slower).

    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
