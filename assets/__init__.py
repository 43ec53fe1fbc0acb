"""The project's data files: arm MJCF, station layouts, shipped checkpoints and their cards.

A package only so that the files install with the wheel (package data) and are found through
:mod:`importlib.resources` wherever the package is installed. It holds no code besides
:func:`path` and imports nothing of the project: every layer may use it.
"""

from importlib.resources import files
from pathlib import Path


def path(*parts: str) -> Path:
    """The file or folder ``assets/<parts...>`` on disk (it need not exist).

    MuJoCo, torch and stable-baselines3 open files by name, so assets are read from the
    installed package's folder; a wheel installs as plain files, an editable install or a
    checkout points at the repository's ``assets/``.

    Raises
    ------
    RuntimeError
        When this package is not a folder on disk (imported from a zip archive).
    """
    root = files(__name__)
    if not isinstance(root, Path):
        raise RuntimeError(
            f"the assets package is not a folder on disk ({root!r}); install inspect-env "
            "as files (pip install), not from a zip archive"
        )
    return root.joinpath(*parts)
