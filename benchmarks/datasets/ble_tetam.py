# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Convert the ble_tetam BLE dataset (Daniş et al., CC0) into the product's generic files.

    python benchmarks/datasets/ble_tetam.py [--data ../shared/reference/ble_tetam] --out DIR [--cell 0.2]

Writes into DIR:

* ``layout.yaml``: the 12 fixed sensors as the layout's beacons (reciprocity: the carried tag is our receiver),
  ids = their MAC addresses, heights from ``cnf/tetam.dev``; propagation ``log_distance``.
* ``map.yaml`` + ``map.pgm``: a Nav2 map_server occupancy map of ``occ/tetam_<cell>.occ`` (0 = free, 1 = occupied;
  origin (0, 0): the ``.occ`` cell centres are in the frame of ``tetam.dev``).
* ``survey.yaml``: a histogram survey (``format: beacon_localization/survey_histogram``) of both fingerprint sets
  (``hst/set_*/tetam_multi_rssi.hst``: value i of a histogram is the share of readings at RSSI -100 + i dBm).
* ``walks/<track>.csv`` for every ``trk/*_all_sensors.mbd`` walk (or the ``--tracks`` given): ``stamp, beacon,
  rssi, x, y, z`` (stamp in seconds, beacon = sensor MAC, x y z the tag's ground truth at that reading).

Everything dataset-specific lives here; the product only sees the generic formats.
"""
from __future__ import annotations

import argparse
import ast
import csv
import json
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "reference" / "ble_tetam"
HIST_BIN0_DBM = -100.0  # value i of a histogram is RSSI = -100 + i dBm (the dataset README; 80 values)


def _section(text: str, key: str):
    """Return the Python literal after ``key:`` up to the next top-level section."""
    start = text.index(key + ":") + len(key) + 1
    depth, i = 0, start
    while i < len(text):
        ch = text[i]
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
            if depth == 0:
                return ast.literal_eval(text[start:i + 1].strip())
        i += 1
    raise ValueError(f"unterminated section {key}")


def read_sensors(data: Path) -> dict[str, tuple[float, float, float]]:
    dongles = _section((data / "cnf" / "tetam.dev").read_text(), "Dongles")
    return {mac: tuple(float(v) for v in info[0]) for mac, info in dongles.items()}


def read_occupancy(path: Path) -> tuple[np.ndarray, float, tuple[float, float, float, float]]:
    """(grid (rows = y, cols = x) of 0 free / 1 occupied, cell size, limits) of an ``.occ`` file."""
    lines = path.read_text().splitlines()
    limits_text, cell_text = lines[0].split("::")
    (x0, y0), (x1, y1) = ast.literal_eval(limits_text)
    cell = float(cell_text)
    cols = int(round((x1 - x0) / cell)) + 1
    rows = int(round((y1 - y0) / cell)) + 1
    grid = np.zeros((rows, cols), dtype=np.uint8)
    for line in lines[1:]:
        if not line.strip():
            continue
        coord, value = line.split("::")
        x, y = ast.literal_eval(coord)
        c, r = int(round((x - x0) / cell)), int(round((y - y0) / cell))
        if 0 <= r < rows and 0 <= c < cols:
            grid[r, c] = 1 if float(value) > 0.5 else 0
    return grid, cell, (x0, y0, x1, y1)


def write_map(grid: np.ndarray, cell: float, out: Path) -> None:
    """
    Write ``grid`` as a map_server trinary map to ``out``.

    PGM rows top = largest y; 0 (black) occupied, 254 free. The .occ cell centres start at 0, so the true corner is at
    -cell / 2; the map puts its corner at the frame origin instead (obstacles shift by half a cell, 0.1 m at 0.2 m
    cells) so that the floor plan's frame is the dataset's frame (layout, walks).
    """
    image = np.where(grid[::-1] > 0, 0, 254).astype(np.uint8)
    h, w = image.shape
    (out / "map.pgm").write_bytes(f"P5\n{w} {h}\n255\n".encode() + image.tobytes())
    meta = {"image": "map.pgm", "mode": "trinary", "resolution": cell, "origin": [0.0, 0.0, 0.0],
            "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.25}
    (out / "map.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def write_layout(sensors: dict, out: Path) -> None:
    beacons = [{"id": mac, "x": x, "y": y, "z": z, "channel": 0, "tx_power_db": 0.0}
               for mac, (x, y, z) in sensors.items()]
    layout = {"format": "beacon_localization/layout", "floorplan": "map.yaml", "propagation": "log_distance",
              "channels": 1, "beacons": beacons,
              "metadata": {"source": "ble_tetam (Danis et al., CC0): fixed sensors as beacons"}}
    (out / "layout.yaml").write_text(yaml.safe_dump(layout, sort_keys=False))


def write_survey(data: Path, sensors: dict, out: Path) -> int:
    ids = list(sensors)
    points, hists = [], []
    for hst in sorted((data / "hst").glob("set_*/tetam_multi_rssi.hst")):
        fingerprints = _section(hst.read_text(), "Fingerprints")
        for key, per_sensor in fingerprints.items():
            xyz = ast.literal_eval(key) if isinstance(key, str) else key
            row = np.zeros((len(ids), 80))
            for s, mac in enumerate(ids):
                tags = per_sensor.get(mac, {})
                for values in tags.values():
                    row[s, :len(values)] = values[:80]
            points.append([float(v) for v in xyz])
            hists.append(row)
    bins = HIST_BIN0_DBM + np.arange(80)
    survey = {"format": "beacon_localization/survey_histogram", "beacons": ids, "bins": bins.tolist(),
              "points": points, "histograms": np.round(np.array(hists), 6).tolist(),
              "metadata": {"source": "ble_tetam hst/set_1 + set_2"}}
    (out / "survey.yaml").write_text(yaml.safe_dump(survey, default_flow_style=None, sort_keys=False))
    return len(points)


def write_walk(track: Path, out: Path) -> int:
    rows = 0
    with track.open() as src, out.open("w", newline="") as dst:
        writer = csv.writer(dst)
        writer.writerow(["stamp", "beacon", "rssi", "x", "y", "z"])
        for line in src:
            parts = [p.strip() for p in line.split(",")]
            if len(parts) < 7:
                continue
            writer.writerow([parts[0], parts[1], parts[3], parts[4], parts[5], parts[6]])
            rows += 1
    return rows


def convert(data: Path, out: Path, *, cell: float = 0.2, tracks: list[Path] | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    sensors = read_sensors(data)
    grid, cell, _ = read_occupancy(data / "occ" / f"tetam_{cell:g}.occ")
    write_map(grid, cell, out)
    write_layout(sensors, out)
    survey_points = write_survey(data, sensors, out)
    (out / "walks").mkdir(exist_ok=True)
    walks = {}
    for track in tracks or sorted((data / "trk").glob("*_all_sensors.mbd")):
        name = track.name.replace("_all_sensors.mbd", "").replace(".mbd", "")
        walks[name] = write_walk(track, out / "walks" / f"{name}.csv")
    return {"sensors": len(sensors), "map": list(grid.shape), "cell": cell, "survey_points": survey_points,
            "walks": walks}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cell", type=float, default=0.2, choices=[0.1, 0.2, 0.5, 1.0])
    parser.add_argument("--tracks", type=Path, nargs="*", default=None, help="walk files (.mbd); default: all in trk/")
    args = parser.parse_args(argv)
    if not (args.data / "cnf" / "tetam.dev").exists():
        print(f"ble_tetam: error: {args.data} is not the ble_tetam dataset (no cnf/tetam.dev)", file=sys.stderr)
        return 2
    print(json.dumps(convert(args.data, args.out, cell=args.cell, tracks=args.tracks)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
