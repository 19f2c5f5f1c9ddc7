"""Regenerate the bundled warehouse map: `python -m deploy.maps.make_warehouse`.

40 m x 25 m at 0.1 m (400 x 250 cells). Five double-sided shelf rows between x = 8 and x = 32 with a
cross aisle at x = 19.5..21.5, 2 m aisles, a packing area along the bottom wall, a charging area on the
left, pillars in the open area at the top. Station names are stored in warehouse.yaml (`stations`).
"""

from pathlib import Path

import numpy as np

from shared.maps import OccupancyMap

RES = 0.1
W, H = 40.0, 25.0


def build() -> OccupancyMap:
    occ = np.zeros((int(H / RES), int(W / RES)), dtype=bool)

    def block(x0, y0, x1, y1):
        occ[int(round(y0 / RES)):int(round(y1 / RES)), int(round(x0 / RES)):int(round(x1 / RES))] = True

    block(0, 0, W, 0.2)
    block(0, H - 0.2, W, H)
    block(0, 0, 0.2, H)
    block(W - 0.2, 0, W, H)
    shelf_rows = [5.0, 8.0, 11.0, 14.0, 17.0]
    for y in shelf_rows:
        block(8.0, y, 19.5, y + 1.0)
        block(21.5, y, 32.0, y + 1.0)
    for x in (12.0, 20.0, 28.0):  # pillars in the open area
        block(x, 21.0, x + 0.4, 21.4)
    block(34.0, 9.0, 35.0, 14.0)  # a rack by the right wall
    stations: dict[str, dict[str, tuple[float, float]]] = {"pickup": {}, "packing": {}, "charging": {}}
    aisles = [6.5 + 3.0 * i for i in range(4)] + [4.0, 19.0]  # between shelf rows, and outside them
    for ai, y in enumerate(sorted(aisles)):
        for xi, x in enumerate((10.0, 14.0, 18.0, 23.0, 27.0, 31.0)):
            stations["pickup"][f"P{ai}{xi}"] = (x, y)
    for i, x in enumerate((10.0, 15.0, 20.0, 25.0, 30.0)):
        stations["packing"][f"K{i}"] = (x, 1.2)
    for i, y in enumerate((7.0, 16.0, 20.0)):
        stations["packing"][f"K{5 + i}"] = (38.5, y)
    n = 0
    for x in (1.2, 3.2, 5.2):
        for y in (3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 23.8):
            stations["charging"][f"C{n:02d}"] = (x, y)
            n += 1
    return OccupancyMap(occ, RES, (0.0, 0.0), stations, name="warehouse")


if __name__ == "__main__":
    out = Path(__file__).resolve().parent / "warehouse.yaml"
    build().save(out)
    print(f"wrote {out} and {out.with_suffix('.pgm')}")
