"""One AFM force-extension curve, normalised (nm, pN, tension positive)."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np


@dataclasses.dataclass(frozen=True)
class AFMCurve:
    """A retraction curve: extension from the contact point (nm), force (pN, tension > 0).

    `speed` (nm/s) and `spring_constant` (pN/nm) are None when the file does not
    say; `metadata` keeps whatever else the file's header carried.

    Attributes:
        extension: [T] nm, from the contact point (stored as a float array).
        force: [T] pN, tension positive (stored as a float array).
        name: The curve's name.
        source: The file it came from.
        speed: Retraction speed, nm/s; None: not given.
        spring_constant: Cantilever spring constant, pN/nm; None: not given.
        metadata: Whatever else the file's header carried.

    Raises:
        ValueError: `extension` and `force` are not 1-D arrays of one length.
    """

    extension: np.ndarray  # [T] nm
    force: np.ndarray  # [T] pN
    name: str
    source: str = ""  # the file it came from
    speed: float | None = None  # retraction speed, nm/s
    spring_constant: float | None = None  # cantilever, pN/nm
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        x = np.asarray(self.extension, dtype=float)
        f = np.asarray(self.force, dtype=float)
        if x.ndim != 1 or x.shape != f.shape:
            raise ValueError(
                f"AFMCurve {self.name!r}: extension {x.shape} and force {f.shape} must be "
                "1-D arrays of one length"
            )
        object.__setattr__(self, "extension", x)
        object.__setattr__(self, "force", f)

    def __len__(self) -> int:
        return int(self.extension.shape[0])


def check_curve_list(owner: str, curves, allowed: tuple = (AFMCurve,)) -> list:
    """`curves` as a list, or TypeError naming the first item that is not one of `allowed`
    (a path, a number, an array, None: what to do instead is in the message)."""
    names = " or ".join(cls.__name__ for cls in allowed)
    hint = "; load files with sb.load_afm(path)"
    if isinstance(curves, str | bytes | pathlib.PurePath) or isinstance(curves, allowed):
        raise TypeError(
            f"{owner}: curves must be a list of {names}, got one {type(curves).__name__}{hint}"
        )
    if isinstance(curves, np.ndarray):
        raise TypeError(f"{owner}: curves must be a list of {names}, got a NumPy array{hint}")
    curves = list(curves)
    for i, c in enumerate(curves):
        if not isinstance(c, allowed):
            raise TypeError(
                f"{owner}: curves[{i}] is {c!r:.60} (a {type(c).__name__}), not an {names}{hint}"
            )
    return curves
