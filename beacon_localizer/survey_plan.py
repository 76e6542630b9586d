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
The survey-plan file (``format: beacon_localization/survey_plan``): fingerprint spots per region.

Written by the APEC planner (:mod:`beacon_planner.apec`, which documents the format), read here by the ``knn``
localizer, which takes the spots as its survey database.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from beacon_sim.fileio import read_yaml
from beacon_sim.validate import Fields, number_array

SURVEY_FORMAT = "beacon_localization/survey_plan"


class SurveyPlan(NamedTuple):
    points: np.ndarray  # (sum(counts), 2), grouped by region in `regions` order
    regions: list[str]  # region names
    counts: np.ndarray  # (N,) int, fingerprints per region

    def labels(self) -> np.ndarray:
        """Return the region name of every point."""
        return np.repeat(np.array(self.regions, dtype=object), self.counts)


def load_survey_plan(path: str | Path) -> SurveyPlan:
    """Read a survey plan: (points (N, 2), region names, counts). Bad files raise :class:`ConfigError`."""
    return survey_plan_from_dict(read_yaml(path), str(path))


def survey_plan_from_dict(data: object, source: str) -> SurveyPlan:
    f = Fields(data, source)
    f.unknown_keys(["format", "floorplan", "floorplan_hash", "propagation", "layout", "fingerprints",
                    "expected_loss", "regions", "metadata"])
    if f.string("format", SURVEY_FORMAT) != SURVEY_FORMAT:
        raise f.error("format", f"expected {SURVEY_FORMAT!r}")
    items = f.sequence("regions")
    if not items:
        raise f.error("regions", "needs at least one region")
    names, counts, points = [], [], []
    for i, item in enumerate(items):
        fld = f"regions[{i}]"
        rf = Fields(item, source, fld)
        rf.unknown_keys(["name", "count", "priority", "frequency", "neighbors", "confusion", "points"])
        name = rf.string("name")
        if name in names:
            raise rf.error("name", f"duplicate region name {name!r}")
        count = rf.integer("count", minimum=1)
        pts = number_array(rf.raw("points"), source, f"{fld}.points", (None, 2))
        if len(pts) != count:
            raise rf.error("points", f"region {name!r} has count {count} but {len(pts)} points")
        names.append(name)
        counts.append(count)
        points.append(pts)
    counts_arr = np.array(counts, dtype=int)
    if f.has("fingerprints") and f.integer("fingerprints") != int(counts_arr.sum()):
        raise f.error("fingerprints", f"is {f.integer('fingerprints')} but the region counts sum to {counts_arr.sum()}")
    return SurveyPlan(np.concatenate(points), names, counts_arr)
