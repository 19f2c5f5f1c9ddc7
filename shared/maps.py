"""Occupancy maps: the ROS map_server format, a small ASCII format for tests, inflation and closures.

Grid convention: `occupied[row, col]`, row 0 is the row at the map origin's y (the bottom of the PGM
image; images are flipped on load), col 0 at the origin's x. A world point (x, y) lies in cell
(row, col) = (floor((y - oy) / res), floor((x - ox) / res)).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from PIL import Image
from scipy import ndimage

from shared.errors import ValidationError
from shared.model import Point

BoolGrid = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Rect:
    """An axis-aligned rectangle in world coordinates (metres)."""

    x0: float
    y0: float
    x1: float
    y1: float

    def __post_init__(self) -> None:
        if not (self.x1 > self.x0 and self.y1 > self.y0):
            raise ValidationError(f"rectangle needs x1 > x0 and y1 > y0, got {self}")

    def contains(self, p: Point) -> bool:
        """True if p lies inside the rectangle or on its border."""
        return self.x0 <= p[0] <= self.x1 and self.y0 <= p[1] <= self.y1

    def to_list(self) -> list[float]:
        """[x0, y0, x1, y1] in metres, the form messages and files carry."""
        return [self.x0, self.y0, self.x1, self.y1]

    @classmethod
    def from_list(cls, v: Any) -> Rect:
        """Parse [x0, y0, x1, y1] (metres) from unvalidated input; ValidationError if it is not one."""
        try:
            x0, y0, x1, y1 = (float(a) for a in v)
        except (TypeError, ValueError):
            raise ValidationError(f"a rectangle is [x0, y0, x1, y1], got {v!r}") from None
        return cls(x0, y0, x1, y1)


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """A static occupancy grid plus temporary closures. `version` changes whenever what is blocked does.

    Attributes:
        occupied: bool [rows, cols], the static obstacles (grid convention in the module docstring).
        resolution: cell side in metres.
        origin: world coordinates (metres) of the corner of cell (0, 0).
        stations: kind ("pickup", "packing", "charging") -> {name: (x, y) in metres}.
        closures: rectangles currently closed (e.g. a blocked road), blocked on top of `occupied`.
        version: changes whenever what is blocked does; distance caches are keyed by it.
        name: the map's name (its file stem when loaded), also part of the cache keys.
    """

    occupied: BoolGrid  # bool [rows, cols]
    resolution: float
    origin: Point = (0.0, 0.0)
    stations: dict[str, dict[str, Point]] = field(default_factory=dict)  # kind -> {name: (x, y)}
    closures: tuple[Rect, ...] = ()
    version: int = 0
    name: str = "map"
    _blocked: BoolGrid = field(init=False, repr=False)

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupied, dtype=bool)
        if occ.ndim != 2 or occ.size == 0:
            raise ValidationError("an occupancy map needs a non-empty 2-D grid")
        if not (self.resolution > 0):
            raise ValidationError(f"map resolution must be > 0, got {self.resolution}")
        object.__setattr__(self, "occupied", occ)
        blocked = occ.copy()
        for r in self.closures:
            blocked[self._rect_slices(r)] = True
        object.__setattr__(self, "_blocked", blocked)

    # --- geometry -------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid."""
        rows, cols = self.occupied.shape
        return rows, cols

    @property
    def width(self) -> float:
        """Extent along x in metres."""
        cols: int = self.occupied.shape[1]
        return cols * self.resolution

    @property
    def height(self) -> float:
        """Extent along y in metres."""
        rows: int = self.occupied.shape[0]
        return rows * self.resolution

    @property
    def blocked(self) -> BoolGrid:
        """Occupied cells and closed rectangles (read-only view)."""
        v = self._blocked.view()
        v.flags.writeable = False
        return v

    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the whole grid in world coordinates (metres)."""
        ox, oy = self.origin
        return ox, oy, ox + self.width, oy + self.height

    def cell_of(self, p: Point) -> tuple[int, int]:
        """(row, col) of the cell holding world point p; may be outside the grid."""
        ox, oy = self.origin
        return (int(math.floor((p[1] - oy) / self.resolution)), int(math.floor((p[0] - ox) / self.resolution)))

    def cells_of(self, pts: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Rows and cols of the cells holding points [K, 2] (metres); may be outside the grid."""
        xy = np.asarray(pts, dtype=float).reshape(-1, 2)
        rows = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        cols = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        return rows, cols

    def center_of(self, row: int, col: int) -> Point:
        """World coordinates (metres) of the centre of cell (row, col)."""
        ox, oy = self.origin
        return (ox + (col + 0.5) * self.resolution, oy + (row + 0.5) * self.resolution)

    def in_bounds(self, p: Point) -> bool:
        """True if p lies on the grid."""
        r, c = self.cell_of(p)
        return 0 <= r < self.shape[0] and 0 <= c < self.shape[1]

    def is_free(self, p: Point, radius: float = 0.0) -> bool:
        """True if a disc of `radius` metres centred at p overlaps nothing blocked and stays on the map."""
        if not self.in_bounds(p):
            return False
        r, c = self.cell_of(p)
        return not self.inflated(radius)[r, c]

    def check_point(self, p: Point, what: str, radius: float = 0.0) -> None:
        """Raise a ValidationError naming `what` if p is outside the map or inside an obstacle."""
        if not self.in_bounds(p):
            x0, y0, x1, y1 = self.bounds()
            raise ValidationError(
                f"{what} ({p[0]:g}, {p[1]:g}) is outside the map [{x0:g}..{x1:g}] x [{y0:g}..{y1:g}]"
            )
        if self._blocked[self.cell_of(p)]:
            raise ValidationError(f"{what} ({p[0]:g}, {p[1]:g}) is inside an obstacle")
        if radius > 0 and not self.is_free(p, radius):
            raise ValidationError(
                f"{what} ({p[0]:g}, {p[1]:g}) is closer than the robot radius {radius:g} m to an obstacle"
            )

    # --- inflation ------------------------------------------------------------------------------
    def inflated(self, radius: float) -> BoolGrid:
        """Cells a disc of `radius` metres centred there would overlap (blocked or off the map). Cached."""
        key = round(float(radius), 6)
        cache: dict[float, BoolGrid] = self.__dict__.setdefault("_inflated_cache", {})
        grid = cache.get(key)
        if grid is None:
            if key <= 0:
                grid = self._blocked.copy()
            else:
                # The map border counts as a wall: pad with blocked cells before the transform.
                padded = np.pad(~self._blocked, 1, constant_values=False)
                dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * self.resolution
                # A cell is blocked when the nearest blocked cell centre is within radius + half a cell.
                grid = dist < key + 0.5 * self.resolution
            grid.flags.writeable = False
            cache[key] = grid
        return grid

    # --- changes ----------------------------------------------------------------------------------
    def with_closures(self, closures: Iterable[Rect], version: int | None = None) -> OccupancyMap:
        """The same static map with `closures` (the full current set) blocked, under a new version."""
        return OccupancyMap(
            self.occupied, self.resolution, self.origin, self.stations, tuple(closures),
            self.version + 1 if version is None else version, self.name,
        )

    def _rect_slices(self, r: Rect) -> tuple[slice, slice]:
        ox, oy = self.origin
        c0 = max(0, int(math.floor((r.x0 - ox) / self.resolution)))
        c1 = min(self.shape[1], int(math.ceil((r.x1 - ox) / self.resolution)))
        r0 = max(0, int(math.floor((r.y0 - oy) / self.resolution)))
        r1 = min(self.shape[0], int(math.ceil((r.y1 - oy) / self.resolution)))
        return slice(r0, r1), slice(c0, c1)

    # --- formats --------------------------------------------------------------------------------
    @classmethod
    def from_ascii(
        cls, text: str, resolution: float = 1.0, origin: Point = (0.0, 0.0), name: str = "ascii"
    ) -> OccupancyMap:
        """A map from text: '#' is occupied, anything else free; the first line is the top row (largest y).

        Short lines are padded with '#'; `resolution` is the cell side in metres.
        """
        lines = [ln for ln in text.strip("\n").splitlines() if ln.strip()]
        if not lines:
            raise ValidationError("ASCII map is empty")
        width = max(len(ln) for ln in lines)
        grid = np.array([[ch == "#" for ch in ln.ljust(width, "#")] for ln in lines], dtype=bool)
        return cls(grid[::-1].copy(), resolution, origin, name=name)

    @classmethod
    def load(cls, yaml_path: str | Path) -> OccupancyMap:
        """Load a ROS map_server map (map.yaml plus its PGM/PNG image), including jitfleet `stations`.

        Every problem with the files is a ValidationError naming the file.
        """
        yaml_path = Path(yaml_path)
        try:
            meta: Any = yaml.safe_load(yaml_path.read_text())
        except OSError as e:
            raise ValidationError(f"cannot read map file {yaml_path}: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise ValidationError(f"map file {yaml_path} is not valid YAML: {e}") from None
        if not isinstance(meta, dict):
            raise ValidationError(f"map file {yaml_path} must be a YAML mapping")
        for key in ("image", "resolution", "origin"):
            if key not in meta:
                raise ValidationError(f"map file {yaml_path}: missing '{key}'")
        image_path = (yaml_path.parent / meta["image"]).resolve()
        try:
            img: Image.Image = Image.open(image_path)
            img.load()
        except (OSError, ValueError) as e:
            raise ValidationError(f"map image {image_path}: {e}") from None
        if img.mode not in ("L", "1", "I", "I;16"):
            img = img.convert("L")
        pixels = np.asarray(img, dtype=float)
        maxval = 255.0 if pixels.max(initial=0) <= 255 else float(pixels.max())
        negate = int(meta.get("negate", 0))
        occ_p = pixels / maxval if negate else (maxval - pixels) / maxval
        # Trinary: occupied above occupied_thresh, free below free_thresh, unknown between. Planning
        # never drives through unknown cells, so everything that is not free counts as occupied.
        free_thresh = float(meta.get("free_thresh", 0.196))
        occupied = ~(occ_p < free_thresh)
        origin = meta["origin"]
        stations = {
            kind: {n: (float(p[0]), float(p[1])) for n, p in (named or {}).items()}
            for kind, named in (meta.get("stations") or {}).items()
        }
        return cls(occupied[::-1].copy(), float(meta["resolution"]), (float(origin[0]), float(origin[1])),
                   stations, name=yaml_path.stem)

    def save(self, yaml_path: str | Path) -> None:
        """Write map.yaml + PGM in the ROS map_server format (static occupancy only, not closures)."""
        yaml_path = Path(yaml_path)
        pgm = yaml_path.with_suffix(".pgm")
        img = np.where(self.occupied[::-1], 0, 254).astype(np.uint8)
        Image.fromarray(img, mode="L").save(pgm)
        meta: dict[str, Any] = {
            "image": pgm.name,
            "resolution": self.resolution,
            "origin": [self.origin[0], self.origin[1], 0.0],
            "negate": 0,
            "occupied_thresh": 0.65,
            "free_thresh": 0.196,
            "mode": "trinary",
        }
        if self.stations:
            meta["stations"] = {k: {n: list(p) for n, p in v.items()} for k, v in self.stations.items()}
        yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))

    def station_points(self, kind: str) -> dict[str, Point]:
        """{name: (x, y) in metres} of the stations of `kind` (a copy; empty if there are none)."""
        return dict(self.stations.get(kind, {}))


def merge_rects(occ: npt.ArrayLike) -> list[tuple[int, int, int, int]]:
    """Greedy merge of True cells into rectangles (c0, r0, c1, r1), half-open, covering occ exactly."""
    todo = np.array(occ, dtype=bool)
    H, W = todo.shape
    out: list[tuple[int, int, int, int]] = []
    for r in range(H):
        row = todo[r]
        if not row.any():
            continue
        c = 0
        while c < W:
            if not row[c]:
                c += 1
                continue
            c1 = c
            while c1 < W and row[c1]:
                c1 += 1
            r1 = r + 1
            while r1 < H and todo[r1, c:c1].all():
                r1 += 1
            todo[r:r1, c:c1] = False
            out.append((c, r, c1, r1))
            c = c1
    return out


def default_map_path() -> Path:
    """The bundled warehouse map, deploy/maps/warehouse.yaml."""
    return Path(__file__).resolve().parent.parent / "deploy" / "maps" / "warehouse.yaml"
