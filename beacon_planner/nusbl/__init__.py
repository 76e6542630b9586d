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
``nu-sbl``: beacon positions and non-uniform transmit powers for sequence-based localization.

After Deora & Krishnamachari, "Harnessing Non-Uniform Transmit Power Levels for Improved Sequence Based
Localization".

SBL locates a receiver to a *face*: a connected region of the floor where the order of the mean RSS values of the n
beacons is the same (:mod:`beacon_localizer.facemap`). The planner shrinks the faces:

* **Max-Area** objective: the area of the largest face under the ``log_distance`` mean model
  RSS_l(v) = P_l - P_d0 - 10 eta log10(d_lv / d0) - wall_loss_db * walls_lv. Equal powers give the bisector
  arrangement, unequal powers Apollonius circles |v - b_i| / |v - b_j| = 10^((P_i - P_j) / (10 eta)); walls enter
  through the path features and cut faces (a face never connects through a wall), the paper's stated future work.
* **mean-error** objective: the expected SBL error E||v - c(face(rss))|| under Gaussian fading, by Monte Carlo over a
  fixed, seeded set of sample points and standard-normal draws (common random numbers: every layout sees the same
  draws, so the annealer compares layouts, not noise).
* **Simulated annealing** (:mod:`beacon_planner.annealing`) over the powers of a fixed topology (``power``), the
  positions at equal power (``position``) or both (``joint``), powers within [--power-min, --power-max]. Besides
  random moves of one beacon, a share ``--target-moves`` of the moves (max-area) aims at the largest face: a beacon
  and its rank neighbour at a random cell of that face are made equal there, by power or by sliding the beacon
  along the ray from the cell, so their equal-RSS locus cuts the face (:meth:`MoveSet.toward`). With
  ``--refine-iterations`` the best layout is annealed further, with small moves, on a grid twice as fine.
* **Minimax polish** (:func:`polish`, ``--polish-steps``): annealed optima have many faces of nearly the largest
  area, which no one-beacon move shrinks together; trust-region linear programs over smoothed, differentiable face
  areas (:func:`soft_face_area`) move all beacons at once to shrink them all, each step confirmed on a fine grid.
* **ZOOM**: for each zone box, the powers alone are re-optimised so that Max-Area *inside the box* is minimal; the
  layout records one power vector per zone (a receiver known to be in a zone asks the beacons for its vector).

Faces are computed on a grid of cell size ``resolution`` (:class:`FaceAreaObjective`); moving one beacon only
recomputes that beacon's column of mean RSS and its n - 1 pairwise orders. A cell's rank vector is hashed as the XOR
of one random 64-bit key per pair (i, j), i < j, with RSS_i >= RSS_j, so a move XORs in the keys of the pairs whose
order flipped; cells sharing a hash are grouped with one sort and only the largest groups are split into connected
faces (8-neighbours not separated by a wall, as in the face map), largest first until no group can beat the best face.

Modules: :mod:`~beacon_planner.nusbl.moves` (the layouts being annealed and the moves), :mod:`~.ranks` (incremental
mean RSS columns and rank hashing), :mod:`~.objectives` (Max-Area, mean error, the annealing problem),
:mod:`~.polish` (the minimax polish), :mod:`~.config` (settings, ZOOM zones, CLI flags) and :mod:`~.planner`
(:func:`optimise` and the registered ``nu-sbl`` planner). This package re-exports their public names.
"""
from __future__ import annotations

from .config import (OBJECTIVES, OPTIMIZE, POLISH_MAX_CELLS, NusblConfig, NusblOptions, Zone, check_profile,
                     config_from_request, parse_zones, zones_from_file)
from .moves import BeaconState, MoveSet, reflect
from .objectives import FaceAreaObjective, MeanErrorObjective, NusblProblem
from .planner import build_objective, optimise, plan_nusbl, random_state, start_state  # registers "nu-sbl"
from .polish import PolishConfig, PolishResult, polish, soft_face_area
from .ranks import SiteColumns, hash_change, pair_keys, rank_hash, torch_threads

__all__ = ["OBJECTIVES", "OPTIMIZE", "POLISH_MAX_CELLS", "BeaconState", "FaceAreaObjective", "MeanErrorObjective",
           "MoveSet", "NusblConfig", "NusblOptions", "NusblProblem", "PolishConfig", "PolishResult", "SiteColumns",
           "Zone", "build_objective", "check_profile", "config_from_request", "hash_change", "optimise", "pair_keys",
           "parse_zones", "plan_nusbl", "polish", "random_state", "rank_hash", "reflect", "soft_face_area",
           "start_state", "torch_threads", "zones_from_file"]
