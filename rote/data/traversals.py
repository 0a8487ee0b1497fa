"""``traversals.json``: which scans form each traversal, in driving order, and
where each scan was taken.

::

    {
      "format": "rote-traversals/1",
      "traversals": [
        {"name": "0", "frames": ["000000", "000001", ...],
         "positions": [[x, y, z], ...]},           # sensor position, world frame
        ...
      ],
      ...                                          # free-form extras
    }

The positions are the translations of the scans' poses; they are stored so
that a tool can group scans by place without reading every pose file.
Extras written by ``rote simulate``: ``generator`` (preset, seed, sizes),
``instances`` (for each traversal, the instance ids of its moving and
parked objects) and ``persistent_instances`` (parked cars that stay in
place in every traversal).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rote.utils.atomic import atomic_write_text

FORMAT = "rote-traversals/1"


@dataclass
class Traversal:
    name: str
    frames: list  # frame ids (str), in driving order
    positions: np.ndarray  # (F, 3) float64 sensor positions, world frame

    def __post_init__(self):
        self.frames = [str(f) for f in self.frames]
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.shape != (len(self.frames), 3):
            raise ValueError(
                f"traversal {self.name!r}: positions must be ({len(self.frames)}, 3), one per frame, "
                f"got shape {pos.shape}"
            )
        if not np.isfinite(pos).all():
            raise ValueError(f"traversal {self.name!r}: positions have non-finite values")
        self.positions = pos

    def __len__(self) -> int:
        return len(self.frames)


@dataclass
class TraversalSet:
    traversals: list
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        seen = {}
        for t, trav in enumerate(self.traversals):
            for k, f in enumerate(trav.frames):
                if f in seen:
                    raise ValueError(
                        f"frame {f} appears twice in traversals.json "
                        f"(traversals {self.traversals[seen[f][0]].name!r} and {trav.name!r})"
                    )
                seen[f] = (t, k)
        self._where = seen

    def __len__(self) -> int:
        return len(self.traversals)

    def __iter__(self):
        return iter(self.traversals)

    def __getitem__(self, i) -> Traversal:
        return self.traversals[i]

    @property
    def frames(self) -> list:
        return [f for t in self.traversals for f in t.frames]

    @property
    def traversal_of(self) -> dict:
        """Frame id -> the name of the traversal it belongs to."""
        return {f: self.traversals[t].name for f, (t, _) in self._where.items()}

    def locate(self, frame_id) -> tuple[int, int]:
        """(traversal index, position in it) of a frame."""
        try:
            return self._where[str(frame_id)]
        except KeyError:
            raise ValueError(f"frame {frame_id} is in no traversal of traversals.json") from None


def read_traversals(path) -> TraversalSet:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing traversal metadata: {path}")
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("traversals"), list):
        raise ValueError(f"{path}: expected an object with a 'traversals' list")
    fmt = doc.get("format", FORMAT)
    if fmt != FORMAT:
        raise ValueError(f"{path}: unknown format {fmt!r} (this rote reads {FORMAT!r})")
    try:
        travs = [_traversal_of(t, i) for i, t in enumerate(doc["traversals"])]
        extra = {k: v for k, v in doc.items() if k not in ("format", "traversals")}
        return TraversalSet(travs, extra)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _traversal_of(entry, i: int) -> Traversal:
    """A traversal of traversals.json: frames a list of str, positions a list of [x, y, z] numbers."""
    if not isinstance(entry, dict) or "frames" not in entry or "positions" not in entry:
        raise ValueError(f"traversal {i} needs 'frames' and 'positions'")
    name, frames, positions = entry.get("name", i), entry["frames"], entry["positions"]
    if not isinstance(name, (str, int)) or isinstance(name, bool):
        raise ValueError(f"traversal {i}: 'name' must be a str, got {name!r}")
    if not isinstance(frames, list) or not all(isinstance(f, str) and f for f in frames):
        raise ValueError(f"traversal {i}: 'frames' must be a list of frame ids (non-empty str)")
    rows_ok = isinstance(positions, list) and all(
        isinstance(p, list) and len(p) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
        for p in positions
    )
    if not rows_ok:
        raise ValueError(f"traversal {i}: 'positions' must be a list of [x, y, z] numbers")
    return Traversal(str(name), frames, np.array(positions, dtype=np.float64).reshape(-1, 3))


def write_traversals(path, traversals, **extra) -> Path:
    """Write ``traversals.json``. `traversals`: Traversal objects or a
    TraversalSet; `extra`: JSON-serialisable fields stored alongside."""
    if isinstance(traversals, TraversalSet):
        extra = {**traversals.extra, **extra}
        traversals = traversals.traversals
    TraversalSet(list(traversals))  # validates: no frame twice
    # One line per traversal and per extra field: readable, and diffs stay small.
    lines = [
        f' "format": {json.dumps(FORMAT)}',
        ' "traversals": [\n  '
        + ",\n  ".join(
            json.dumps({"name": t.name, "frames": t.frames, "positions": np.round(t.positions, 4).tolist()})
            for t in traversals
        )
        + "\n ]",
    ]
    lines += [f" {json.dumps(str(k))}: {json.dumps(v)}" for k, v in extra.items()]
    return atomic_write_text(path, "{\n" + ",\n".join(lines) + "\n}\n")
