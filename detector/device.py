"""Which torch device a detector trains, evaluates and scores on: ``auto``, ``cpu`` or ``cuda``.

``auto`` (the default everywhere) is CUDA where torch sees a GPU, else the CPU; ``cuda``
without a GPU is an error that says so. Results are computed in float32 on either device and
returned as numpy arrays on the CPU.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")
"""Device names the ``--device`` options and the config fields accept."""

DEFAULT_DEVICE = "auto"


def resolve_device(
    name: str | torch.device = DEFAULT_DEVICE, owner: str = "device"
) -> torch.device:
    """The torch device ``name`` (one of :data:`DEVICES`, or a ``torch.device``) means here.

    Parameters
    ----------
    name : str or torch.device
        ``"auto"``: CUDA where ``torch.cuda.is_available()``, else CPU; ``"cpu"``; ``"cuda"``.
    owner : str
        What the value was given as, for the error message (e.g. ``"TrainConfig.device"``).

    Raises
    ------
    ValueError
        ``name`` is not one of :data:`DEVICES`, or is ``"cuda"`` where torch sees no GPU.
    """
    import torch  # here, so that configs can check a name without importing torch

    if isinstance(name, torch.device):
        name = name.type
    if name not in DEVICES:
        raise ValueError(f"{owner} is {name!r}; allowed: {', '.join(DEVICES)}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"{owner} is 'cuda' but torch sees no CUDA GPU here (torch {torch.__version__}, "
            f"built for CUDA {torch.version.cuda or 'none'}); use 'auto' or 'cpu'"
        )
    return torch.device(name)


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run the block on ``threads`` torch CPU threads, then restore the previous number."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
