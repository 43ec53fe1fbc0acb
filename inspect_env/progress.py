"""Progress bars for long jobs (tqdm on a terminal, silent when asked)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(
    items: Iterable[T], label: str, show: bool = True, total: int | None = None
) -> Iterator[T]:
    """Iterate over ``items`` with a progress bar labelled ``label`` (none when ``show`` is False).

    ``total`` is the job's full size; a resumed job's bar starts at what was already done.
    """
    if not show:
        yield from items
        return
    done = 0
    if total is not None and isinstance(items, range) and len(items) < total:
        done = total - len(items)
    with tqdm(total=total, initial=done, desc=label, unit="it", dynamic_ncols=True) as bar:
        for item in items:
            yield item
            bar.update(1)
