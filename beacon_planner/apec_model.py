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
APEC's model and search for router sites and per-region survey fingerprint counts.

APEC's model and search (Jin, Jia & Spanos, "APEC: Auto Planner for Efficient Configuration of Indoor Positioning
System"): where to put K routers among M candidate sites and how many of N_tot survey fingerprints to take in each of
N floor regions so that the expected, weighted confusion between neighbouring regions is smallest. ROS-free, numpy.

Inputs
------
* Regions i = 1..N (``FloorPlan.regions``) with priority c_i (HIGH 3, MED 2, LOW 1) and visiting frequency pi_i
  (OFTEN 3, SOME 2, SELDOM 1, normalised to sum to 1).
* Neighbourhood R(i): ``Region.neighbors`` when the floor plan gives it, otherwise the regions whose polygons share a
  stretch of boundary (shapely; touching at a corner only does not count). The relation is made symmetric (union).
* Candidate router sites m = 1..M: the floor plan's candidate sites. Every router transmits at the profile's default
  ``tx_power_db``.

Hierarchical Bayesian signal model (HBSM), per router k (routers are independent given the layout)
-------------------------------------------------------------------------------------------------
* Prior mean mu_ik: the log-distance model's noise-free RSS (dB, walls and sensitivity floor included), averaged over
  up to ``region_samples`` grid points spread over region i's free space (a region is larger than a point; the
  centroid alone would over-weight the middle).
* Region level: theta_ik = mu_ik + g_ik with a neighbourhood Gaussian process over regions,
  Cov(g_i, g_j) = sigma^2 (i = j), rho sigma^2 (j in R(i)), 0 otherwise; sigma = the profile's ``sigma_db``.
* Measurement level: a fingerprint x = theta_i + e, e ~ N(0, sigma^2 I_K); the mean of n_i fingerprints is
  N(theta_i, sigma^2 I / n_i).

Pairwise classifier and its error (the paper's eq. 7-10, re-derived)
--------------------------------------------------------------------
A fingerprint from region m is confused only with a neighbour l. The two are told apart from their own surveys: the
pair's GP prior C = [[1, rho], [rho, 1]] sigma^2 and the data precision diag(n_m, n_l) / sigma^2 give the posterior
covariance of (theta_m, theta_l)::

    P = sigma^2 (C'^-1 + diag(n_m, n_l))^-1,   C'^-1 = [[a, -b], [-b, a]],  a = 1/(1 - rho^2),  b = rho a
    P_mm = sigma^2 (a + n_l) / det,  P_ll = sigma^2 (a + n_m) / det,  det = (a + n_m)(a + n_l) - b^2

and the posterior predictive of a new fingerprint of region i is N(mu_i, s_i^2 I) with s_i^2 = sigma^2 + P_ii (the
planner plugs in the prior means, the expected value of the posterior means). The Bayes rule between the two
predictive densities (equal priors: the localizer does not know pi) says "l" when::

    |x - mu_l|^2 / s_l^2 - |x - mu_m|^2 / s_m^2 < K log(s_m^2 / s_l^2).

Write x = mu_m + s_m z (z ~ N(0, I_K)), D = mu_m - mu_l, a = D / s_m, r = s_m^2 / s_l^2. The rule becomes
r |z + a|^2 - |z|^2 < K log r, i.e. (r - 1)|z|^2 + 2 r a.z + r|a|^2 < K log r.

* LDA, r = 1 (n_m = n_l, so s_m = s_l = s): 2 a.z < -|a|^2, and a.z ~ N(0, |a|^2), so::

      P_m(h(x) = l) = Phi(-|D| / (2 s))                  (eq. 7 with the square root of the variance restored)

* QDA, r != 1 (n_m != n_l): completing the square, (r - 1)|z + c|^2 < K log r + r|a|^2 / (r - 1) with
  c = r a / (r - 1). |z + c|^2 is noncentral chi-square with K degrees of freedom and noncentrality
  lambda = |c|^2 = r^2 |D|^2 / (s_m^2 (r - 1)^2). With the threshold t = K log r / (r - 1) + r |D|^2 / (s_m^2 (r-1)^2)
  (positive for every r != 1)::

      P_m(h(x) = l) = F_ncx2(t; K, lambda)        if r > 1 (the true region's predictive is the wider one)
                      1 - F_ncx2(t; K, lambda)    if r < 1

  As r -> 1 this tends to the LDA value; for |r - 1| < 1e-4 the LDA form is used (the series behind F_ncx2 stops
  converging there, and the two agree to better than 1e-8).

Expected loss (eq. 11) and search
---------------------------------
L(routers, n) = sum_i pi_i sum_{j in R(i)} c_j P_i(h(x) = j). APEC Exhaustive tries every router set and every
allocation n_i >= 1, sum n_i = N_tot (C(N_tot - 1, N - 1) of them); APEC Greedy (Algorithm 1) starts each router set
at one fingerprint per region and adds ``batch`` fingerprints at a time, keeping the best of ``candidates`` random ways
to place them (all ways when there are no more than ``candidates``). Decoupling ranks router sets by their loss under
the uniform allocation and optimises fingerprints only for the best ``decouple`` sets.

The actual loss (eq. 12-13) replaces P_i(h(x) = j) by the share of fresh test fingerprints from region i that a 1-NN
classifier over the simulated survey puts in region j (:func:`simulate_actual_loss`).
"""
from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import shapely
import torch
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree
from scipy.special import chndtr, ndtr

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import expand_ranges, path_features
from beacon_sim.propagation import BeaconTensors, LogDistanceModel, Profile

LDA_TOLERANCE = 1e-4  # |r - 1| below which the pair is treated as equal-variance (see module docstring)
EXHAUSTIVE_LIMIT = 200_000_000  # pair-probability evaluations --exhaustive may spend


# ---- configuration -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ApecConfig:
    """
    Search settings.

    ``fingerprints`` None means 4 per region. ``decouple`` 0 optimises every router set; None means 0 for the
    exhaustive search (the joint optimum) and 10 for the greedy one.
    """

    routers: int = 3  # K
    fingerprints: int | None = None  # N_tot
    rho: float = 0.5  # neighbourhood GP correlation
    batch: int = 1  # b: fingerprints added per greedy step
    candidates: int = 10  # B: random candidates per greedy step
    decouple: int | None = None  # TOP router sets (by uniform allocation) whose fingerprints are optimised; 0 = all
    exhaustive: bool = False
    max_router_sets: int = 20_000  # more combinations than this: a seeded random sample (+ a forward-selected set)
    region_samples: int = 16  # grid points per region for the prior mean mu_i
    seed: int = 0

    def total(self, regions: int) -> int:
        return 4 * regions if self.fingerprints is None else self.fingerprints

    @property
    def top_sets(self) -> int:
        if self.decouple is None:
            return 0 if self.exhaustive else 10
        return self.decouple

    def check(self, regions: int, sites: int) -> None:
        """Raise :class:`ConfigError` naming the flag when a setting cannot work for this problem."""
        if self.routers < 1:
            raise ConfigError("--routers", None, f"must be >= 1, got {self.routers}")
        if self.routers > sites:
            raise ConfigError("--routers", None, f"K = {self.routers} routers but the floor plan has only {sites} "
                                                 f"candidate sites (M)")
        if self.total(regions) < regions:
            raise ConfigError("--fingerprints", None, f"N_tot = {self.total(regions)} is below the number of regions "
                                                      f"N = {regions} (at least one fingerprint per region)")
        if not (0.0 <= self.rho < 1.0):
            raise ConfigError("--rho", None, f"must be in [0, 1), got {self.rho:g}")
        for name, value in (("--batch", self.batch), ("--candidates", self.candidates),
                            ("--max-router-sets", self.max_router_sets), ("--region-samples", self.region_samples)):
            if value < 1:
                raise ConfigError(name, None, f"must be >= 1, got {value}")
        if self.top_sets < 0:
            raise ConfigError("--decouple", None, f"must be >= 0, got {self.decouple}")


# ---- the problem ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ApecProblem:
    """Everything the objective needs, precomputed once per floor plan + profile."""

    plan: FloorPlan
    model: LogDistanceModel
    region_names: tuple[str, ...]
    priority: np.ndarray  # (N,) c_i
    frequency: np.ndarray  # (N,) pi_i, sums to 1
    neighbors: tuple[tuple[int, ...], ...]  # R(i)
    region_shapes: tuple[shapely.Geometry, ...]  # region polygon within the free space
    sites: np.ndarray  # (M, 2)
    region_mean_db: np.ndarray  # (N, M) mu_i for a router at each site
    sigma_db: float
    rho: float
    pair_true: np.ndarray = field(init=False)  # (P,) m of each ordered neighbour pair (m, l)
    pair_other: np.ndarray = field(init=False)  # (P,) l
    pair_weight: np.ndarray = field(init=False)  # (P,) pi_m c_l
    site_pair_dist2: np.ndarray = field(init=False)  # (M, P) (mu_m - mu_l)^2 / sigma^2 per site (site-major: a router
    # set's rows are contiguous; a (P, M) table gathered by columns took 7 s for 20,000 sets of 12 on 2,600 pairs)
    region_pair_start: np.ndarray = field(init=False)  # (N + 1,) region i's pairs: region_pairs[start[i]:start[i+1]]
    region_pairs: np.ndarray = field(init=False)  # (2P,) the pairs with region i as m or as l, by region

    def __post_init__(self):
        pairs = [(m, n) for m, near in enumerate(self.neighbors) for n in near]
        true = np.array([p[0] for p in pairs], dtype=int)
        other = np.array([p[1] for p in pairs], dtype=int)
        object.__setattr__(self, "pair_true", true)
        object.__setattr__(self, "pair_other", other)
        ends = np.concatenate([true, other])
        order = np.argsort(ends, kind="stable")
        object.__setattr__(self, "region_pairs", np.tile(np.arange(len(true)), 2)[order])
        object.__setattr__(self, "region_pair_start",
                           np.searchsorted(ends[order], np.arange(len(self.region_names) + 1)))
        object.__setattr__(self, "pair_weight", self.frequency[true] * self.priority[other])
        diff = (self.region_mean_db[true] - self.region_mean_db[other]) / self.sigma_db
        object.__setattr__(self, "site_pair_dist2", np.ascontiguousarray((diff * diff).T))

    @property
    def num_regions(self) -> int:
        return len(self.region_names)

    @property
    def num_sites(self) -> int:
        return len(self.sites)


def region_neighbors(plan: FloorPlan) -> tuple[tuple[int, ...], ...]:
    """R(i): the listed ``neighbors``, else regions sharing a boundary stretch; symmetric (union of both views)."""
    regions = plan.regions
    index = {r.name: i for i, r in enumerate(regions)}
    scale = max(plan.width, plan.height)
    sets: list[set[int]] = [set() for _ in regions]
    for i, region in enumerate(regions):
        if region.neighbors is not None:
            sets[i].update(index[n] for n in region.neighbors)
            continue
        for j, other in enumerate(regions):
            if j != i and region.shape.boundary.intersection(other.shape.boundary).length > 1e-9 * scale:
                sets[i].add(j)
    for i in range(len(regions)):
        for j in sets[i]:
            sets[j].add(i)
    return tuple(tuple(sorted(s)) for s in sets)


def build_problem(plan: FloorPlan, profile: Profile, *, rho: float = 0.5, region_samples: int = 16) -> ApecProblem:
    """Check the regions and the profile, and precompute mu (N, M). Bad input raises :class:`ConfigError`."""
    src = plan.source or plan.name
    model = profile.model
    if not isinstance(model, LogDistanceModel):
        raise ConfigError(profile.source or profile.name, "model",
                          f"APEC needs a log_distance profile, {profile.name!r} is {profile.kind!r} "
                          f"(use e.g. --propagation log_distance)")
    if model.sigma_db <= 0:
        raise ConfigError(profile.source or profile.name, "sigma_db", "APEC needs shadowing noise sigma_db > 0")
    if not (0.0 <= rho < 1.0):
        raise ConfigError("--rho", None, f"must be in [0, 1), got {rho:g}")
    if not plan.regions:
        raise ConfigError(src, "regions", "APEC needs floor-plan regions (none defined)")
    neighbors = region_neighbors(plan)
    for i, (region, ns) in enumerate(zip(plan.regions, neighbors)):
        if not ns:
            raise ConfigError(src, f"regions[{i}]", f"region {region.name!r} has no neighbour (it shares no boundary "
                                                    f"with another region and lists no neighbors)")
    shapes = []
    for i, region in enumerate(plan.regions):
        shape = region.shape.intersection(plan.free_space)
        if shape.is_empty or shape.area <= 0:
            raise ConfigError(src, f"regions[{i}].polygon", f"region {region.name!r} has no free space")
        shapely.prepare(shape)
        shapes.append(shape)
    sites = np.asarray(plan.candidates, dtype=float)
    samples = [region_grid(s, region_samples) for s in shapes]
    points = np.concatenate(samples)
    beacons = BeaconTensors(torch.as_tensor(sites), torch.eye(len(sites), dtype=torch.float64),
                            torch.full((len(sites),), float(model.tx_power_db), dtype=torch.float64))
    mean = model.mean(path_features(plan, points, sites, dtype=torch.float64), beacons).numpy()
    bounds = np.cumsum([0] + [len(s) for s in samples])
    region_mean = np.stack([mean[a:b].mean(0) for a, b in zip(bounds[:-1], bounds[1:])])
    freq = np.array([r.frequency_weight for r in plan.regions], dtype=float)
    return ApecProblem(plan=plan, model=model, region_names=tuple(r.name for r in plan.regions),
                       priority=np.array([r.priority_weight for r in plan.regions], dtype=float),
                       frequency=freq / freq.sum(), neighbors=neighbors, region_shapes=tuple(shapes), sites=sites,
                       region_mean_db=region_mean, sigma_db=float(model.sigma_db), rho=float(rho))


# ---- region geometry -----------------------------------------------------------------------------------------------
def region_grid(shape: shapely.Geometry, count: int) -> np.ndarray:
    """About ``count`` cell centres of a square grid inside ``shape`` (at least one point: its representative)."""
    minx, miny, maxx, maxy = shape.bounds
    step = math.sqrt(shape.area / max(count, 1))
    for _ in range(4):  # thin or ragged shapes: refine until enough cells fall inside
        xs = np.arange(minx + step / 2, maxx, step)
        ys = np.arange(miny + step / 2, maxy, step)
        grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        inside = grid[shapely.contains_xy(shape, grid[:, 0], grid[:, 1])]
        if len(inside) >= max(1, count // 2):
            return inside
        step /= 2
    point = shape.representative_point()
    return inside if len(inside) else np.array([[point.x, point.y]])


def sample_in_region(shape: shapely.Geometry, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points uniform over ``shape`` (rejection sampling in its bounding box)."""
    minx, miny, maxx, maxy = shape.bounds
    out = np.empty((0, 2))
    while len(out) < count:
        batch = rng.uniform((minx, miny), (maxx, maxy), size=(2 * (count - len(out)) + 16, 2))
        out = np.concatenate([out, batch[shapely.contains_xy(shape, batch[:, 0], batch[:, 1])]])
    return out[:count]


def survey_points(shape: shapely.Geometry, count: int, rng: np.random.Generator) -> np.ndarray:
    """
    Return ``count`` survey spots spread over ``shape``.

    The spots are the k-means (seeded k-means++) centres of a dense grid, i.e. a centroidal Voronoi partition of the
    region; a centre outside a non-convex region moves to its nearest grid point.
    """
    dense = region_grid(shape, max(200, 20 * count))
    if count >= len(dense):
        return dense[rng.choice(len(dense), size=count, replace=count > len(dense))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an empty cluster is re-seeded by kmeans2; no need to warn the user
        centres, _ = kmeans2(dense, count, minit="++", seed=rng)
    outside = ~shapely.contains_xy(shape, centres[:, 0], centres[:, 1])
    if outside.any():
        centres[outside] = dense[cKDTree(dense).query(centres[outside])[1]]
    return centres


# ---- pairwise misclassification --------------------------------------------------------------------------------------
def predictive_variances(n_true, n_other, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """(s_m^2, s_l^2) / sigma^2 for the pair's posterior predictives, from n_m, n_l fingerprints (module docstring)."""
    n_t = np.asarray(n_true, dtype=float)
    n_o = np.asarray(n_other, dtype=float)
    a = 1.0 / (1.0 - rho * rho)
    b = rho * a
    det = (a + n_t) * (a + n_o) - b * b
    return 1.0 + (a + n_o) / det, 1.0 + (a + n_t) / det


def pair_error_probability(dist2, var_true, var_other, dim: int) -> np.ndarray:
    """
    P_m(h(x) = l) for x ~ N(mu_m, s_m^2 I_K) under the Bayes rule between N(mu_m, s_m^2 I) and N(mu_l, s_l^2 I).

    ``dist2`` = |mu_m - mu_l|^2, ``var_true`` = s_m^2, ``var_other`` = s_l^2 (same units), broadcast together;
    ``dim`` = K. LDA (Gaussian CDF) when the variances are equal, QDA (noncentral chi-square) otherwise.
    """
    d2, vt, vo = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (dist2, var_true, var_other)))
    shape = d2.shape
    d2, vt, vo = d2.ravel(), vt.ravel(), vo.ravel()
    r = vt / vo
    a2 = d2 / vt
    out = ndtr(-0.5 * np.sqrt(a2))  # LDA, also the fallback where the QDA series fails
    qda = np.abs(r - 1.0) >= LDA_TOLERANCE
    if qda.any():
        rq, aq = r[qda], a2[qda]
        rm1 = rq - 1.0
        t = dim * np.log(rq) / rm1 + rq * aq / (rm1 * rm1)
        lam = rq * rq * aq / (rm1 * rm1)
        with np.errstate(invalid="ignore"):
            cdf = chndtr(t, dim, lam)  # the ufunc behind scipy.stats.ncx2.cdf, without its per-call checks
        p = np.where(rq > 1.0, cdf, 1.0 - cdf)
        out[qda] = np.where(np.isfinite(p), np.clip(p, 0.0, 1.0), out[qda])
    return out.reshape(shape)


def router_dist2(problem: ApecProblem, routers) -> np.ndarray:
    """|mu_m - mu_l|^2 / sigma^2 summed over the routers of each set: routers (S, K) -> (S, P)."""
    sets = np.atleast_2d(np.asarray(routers, dtype=int))
    return problem.site_pair_dist2[sets].sum(1)


def loss_from_dist2(problem: ApecProblem, dist2: np.ndarray, counts: np.ndarray, dim: int) -> np.ndarray:
    """
    Return eq. 11 for router sets given by their pair distances and for allocations.

    ``dist2``: pair distances (S, P); ``counts``: allocations (A, N). Returns (S, A).
    """
    counts = np.atleast_2d(counts)
    v_t, v_o = predictive_variances(counts[:, problem.pair_true], counts[:, problem.pair_other], problem.rho)
    prob = pair_error_probability(dist2[:, None, :], v_t[None], v_o[None], dim)
    return prob @ problem.pair_weight


def expected_loss(problem: ApecProblem, routers, counts) -> np.ndarray | float:
    """
    Eq. 11, L = sum_i pi_i sum_{j in R(i)} c_j P_i(h(x) = j).

    ``routers``: site indices (K,) or router sets (S, K); ``counts``: fingerprints per region (N,) or (A, N).
    Returns a float, (S,), (A,) or (S, A) following the inputs.
    """
    sets = np.atleast_2d(np.asarray(routers, dtype=int))
    cnt = np.asarray(counts)
    loss = loss_from_dist2(problem, router_dist2(problem, sets), np.atleast_2d(cnt), sets.shape[1])
    if np.ndim(routers) == 1:
        loss = loss[0]
    if cnt.ndim == 1:
        loss = loss[..., 0]
    return float(loss) if np.ndim(loss) == 0 else loss


def pair_probabilities(problem: ApecProblem, routers, counts) -> np.ndarray:
    """P_i(h(x) = j) for one router set and allocation as an (N, N) matrix (zero outside R(i))."""
    sets = np.asarray(routers, dtype=int)[None]
    cnt = np.asarray(counts)[None]
    v_t, v_o = predictive_variances(cnt[:, problem.pair_true], cnt[:, problem.pair_other], problem.rho)
    prob = pair_error_probability(router_dist2(problem, sets), v_t, v_o, sets.shape[1])[0]
    out = np.zeros((problem.num_regions, problem.num_regions))
    out[problem.pair_true, problem.pair_other] = prob
    return out


# ---- fingerprint allocation ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Allocation:
    counts: np.ndarray  # (N,) fingerprints per region
    loss: float
    evaluations: int  # allocations whose loss was computed
    seconds: float = 0.0


def compositions(total: int, parts: int, minimum: int = 1) -> np.ndarray:
    """
    Return every way to write ``total`` as ``parts`` ordered integers >= ``minimum``.

    Shape (C(total - parts (minimum - 1) - 1, parts - 1), parts), lexicographic (stars and bars).
    """
    free = total - parts * minimum
    if free < 0:
        return np.zeros((0, parts), dtype=int)
    bars = np.array(list(itertools.combinations(range(free + parts - 1), parts - 1)), dtype=int).reshape(-1, parts - 1)
    edges = np.concatenate([np.full((len(bars), 1), -1), bars, np.full((len(bars), 1), free + parts - 1)], 1)
    return np.diff(edges, axis=1) - 1 + minimum


def uniform_allocation(parts: int, total: int) -> np.ndarray:
    """floor(total / parts) each; the remainder one each to the first regions."""
    counts = np.full(parts, total // parts, dtype=int)
    counts[: total % parts] += 1
    return counts


def random_allocation(parts: int, total: int, rng: np.random.Generator) -> np.ndarray:
    """One per region, the rest spread uniformly at random (multinomial)."""
    return 1 + rng.multinomial(total - parts, np.full(parts, 1.0 / parts))


def exhaustive_allocation(problem: ApecProblem, routers, total: int, *, chunk: int = 4096) -> Allocation:
    """Return the best of all C(N_tot - 1, N - 1) allocations for one router set (first one on ties)."""
    start = time.perf_counter()
    sets = np.asarray(routers, dtype=int)[None]
    dist2 = router_dist2(problem, sets)
    allocs = compositions(total, problem.num_regions)
    best, best_loss = None, math.inf
    for c0 in range(0, len(allocs), chunk):
        losses = loss_from_dist2(problem, dist2, allocs[c0:c0 + chunk], sets.shape[1])[0]
        i = int(np.argmin(losses))
        if losses[i] < best_loss:
            best, best_loss = allocs[c0 + i], float(losses[i])
    return Allocation(best.copy(), best_loss, len(allocs), time.perf_counter() - start)


def greedy_allocation(problem: ApecProblem, routers, total: int, *, batch: int = 1, candidates: int = 10,
                      rng: np.random.Generator | None = None) -> Allocation:
    """
    Run APEC Greedy (Algorithm 1) for one router set.

    From one fingerprint per region, repeatedly add ``batch`` of them, keeping the best of ``candidates`` random
    placements (multisets of regions drawn with replacement), or of all placements when there are no more than
    ``candidates`` of them.

    A placement changes only the pairs (m, l) with m or l among its regions, so each candidate's loss is the current
    loss plus the change of those pairs' terms: a step costs ``candidates`` x (pairs of ``batch`` regions), not
    ``candidates`` x all pairs (648 regions of a 240 x 120 m office: about 2,600 pairs, 10 a region).
    """
    start = time.perf_counter()
    rng = rng if rng is not None else np.random.default_rng(0)
    sets = np.asarray(routers, dtype=int)[None]
    dim = sets.shape[1]
    dist2 = router_dist2(problem, sets)[0]
    n = problem.num_regions
    counts = np.ones(n, dtype=int)
    weight, true, other = problem.pair_weight, problem.pair_true, problem.pair_other
    current = pair_error_probability(dist2, *predictive_variances(counts[true], counts[other], problem.rho), dim)
    loss = float(current @ weight)
    evaluations = 1
    remaining = total - n
    all_steps: dict[int, np.ndarray] = {}
    while remaining > 0:
        step = min(batch, remaining)
        if step not in all_steps:
            all_steps[step] = (compositions(step, n, minimum=0) if math.comb(n + step - 1, step) <= candidates
                               else np.zeros((0, n), dtype=int))
        increments = all_steps[step]
        if not len(increments):
            picks = rng.integers(0, n, size=(candidates, step))
            increments = (picks[:, :, None] == np.arange(n)).sum(1)
        trial = counts + increments
        rows, pairs = _touched_pairs(problem, increments)
        new = pair_error_probability(dist2[pairs], *predictive_variances(trial[rows, true[pairs]],
                                                                         trial[rows, other[pairs]], problem.rho), dim)
        losses = loss + np.bincount(rows, weights=weight[pairs] * (new - current[pairs]), minlength=len(trial))
        best = int(np.argmin(losses))
        mine = rows == best
        current[pairs[mine]] = new[mine]
        counts, loss = trial[best], float(current @ weight)
        evaluations += len(trial)
        remaining -= step
    return Allocation(counts, loss, evaluations, time.perf_counter() - start)


def _touched_pairs(problem: ApecProblem, increments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, pair) for every pair whose m or l an increment (A, N) changes, each once per row, sorted by row."""
    rows, regions = np.nonzero(increments)
    lo = problem.region_pair_start[regions]
    length = problem.region_pair_start[regions + 1] - lo  # > 0: build_problem refuses a region without neighbours
    flat = expand_ranges(lo, length)
    key = np.unique(np.repeat(rows, length) * len(problem.pair_true) + problem.region_pairs[flat])
    return key // len(problem.pair_true), key % len(problem.pair_true)


# ---- router sets ---------------------------------------------------------------------------------------------------
def all_router_sets(sites: int, routers: int) -> np.ndarray:
    """All C(M, K) router sets, lexicographic, (S, K)."""
    return np.array(list(itertools.combinations(range(sites), routers)), dtype=int).reshape(-1, routers)


def sample_router_sets(sites: int, routers: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """About ``count`` distinct random router sets (sorted rows), for when C(M, K) is too many to enumerate."""
    draws = np.sort(np.argsort(rng.random((count, sites)), axis=1)[:, :routers], axis=1)
    return np.unique(draws, axis=0)


def forward_router_set(problem: ApecProblem, routers: int, counts: np.ndarray) -> np.ndarray:
    """Greedy forward selection: add, K times, the site that lowers the loss (at allocation ``counts``) the most."""
    chosen: list[int] = []
    dist2 = np.zeros((1, len(problem.pair_true)))
    for k in range(routers):
        rest = np.array([s for s in range(problem.num_sites) if s not in chosen])
        trial = dist2 + problem.site_pair_dist2[rest]
        losses = loss_from_dist2(problem, trial, counts[None], k + 1)[:, 0]
        best = int(np.argmin(losses))
        chosen.append(int(rest[best]))
        dist2 = trial[best:best + 1]
    return np.array(sorted(chosen), dtype=int)


# ---- the planner's search ------------------------------------------------------------------------------------------
@dataclass
class ApecSolution:
    routers: np.ndarray  # (K,) site indices
    counts: np.ndarray  # (N,)
    loss: float
    method: str  # "greedy" | "exhaustive"
    router_sets: int  # router sets considered (ranked)
    optimised_sets: int  # router sets whose allocation was optimised
    evaluations: int  # allocation evaluations, ranking included
    exhaustive_router_sets: bool  # False when the router sets were a random sample
    seconds: float
    cancelled: bool = False
    ranking: list[dict] = field(default_factory=list)  # the optimised sets: routers, uniform loss, optimised loss


def solve(problem: ApecProblem, config: ApecConfig, progress=None) -> ApecSolution:
    """Run APEC Greedy (default) or APEC Exhaustive with optional router/fingerprint decoupling. Seeded."""
    start = time.perf_counter()
    n, m, k = problem.num_regions, problem.num_sites, config.routers
    config.check(n, m)
    total = config.total(n)
    rng = np.random.default_rng(config.seed)
    n_sets = math.comb(m, k)
    complete = n_sets <= config.max_router_sets
    if config.exhaustive and not complete:
        raise ConfigError("--exhaustive", None, f"C(M={m}, K={k}) = {n_sets} router sets exceed --max-router-sets "
                                                f"{config.max_router_sets}; use the greedy search")
    uniform = uniform_allocation(n, total)
    if complete:
        sets = all_router_sets(m, k)
    else:
        sets = np.unique(np.concatenate([sample_router_sets(m, k, config.max_router_sets, rng),
                                         forward_router_set(problem, k, uniform)[None]]), axis=0)
    top = len(sets) if config.top_sets == 0 else min(config.top_sets, len(sets))
    if config.exhaustive:
        work = math.comb(total - 1, n - 1) * top * max(1, len(problem.pair_true))
        if work > EXHAUSTIVE_LIMIT:
            raise ConfigError("--exhaustive", None, f"C(N_tot-1, N-1) = {math.comb(total - 1, n - 1)} allocations for "
                                                    f"each of {top} router sets is too much work; use the greedy "
                                                    f"search or a smaller --decouple")
    uniform_loss = np.concatenate([loss_from_dist2(problem, router_dist2(problem, sets[s0:s0 + 2048]), uniform[None],
                                                   k)[:, 0] for s0 in range(0, len(sets), 2048)])
    order = np.argsort(uniform_loss, kind="stable")[:top]
    evaluations = len(sets)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    ranking = []
    cancelled = False
    for rank, s in enumerate(order):
        if progress is not None:
            if progress.cancelled():
                cancelled = True
                break
            progress(rank / len(order), f"router set {rank + 1}/{len(order)}",
                     loss=best[0] if best else float(uniform_loss[s]))
        if config.exhaustive:
            alloc = exhaustive_allocation(problem, sets[s], total)
        else:
            alloc = greedy_allocation(problem, sets[s], total, batch=config.batch, candidates=config.candidates,
                                      rng=rng)
        evaluations += alloc.evaluations
        ranking.append({"routers": sets[s].tolist(), "uniform_loss": float(uniform_loss[s]), "loss": alloc.loss})
        if best is None or alloc.loss < best[0]:
            best = (alloc.loss, sets[s], alloc.counts)
    if best is None:  # cancelled before any set was optimised: the best uniform-allocation set
        s = order[0]
        best = (float(uniform_loss[s]), sets[s], uniform)
    if progress is not None and not cancelled:
        progress(1.0, "done", loss=best[0])
    return ApecSolution(routers=np.asarray(best[1]), counts=np.asarray(best[2]), loss=float(best[0]),
                        method="exhaustive" if config.exhaustive else "greedy", router_sets=len(sets),
                        optimised_sets=len(ranking), evaluations=int(evaluations), exhaustive_router_sets=complete,
                        seconds=time.perf_counter() - start, cancelled=cancelled, ranking=ranking)


# ---- objective consistency (eq. 12-13) -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ActualLoss:
    loss: float  # eq. 12-13: sum_i pi_i sum_{j in R(i)} c_j Phat_i(j)
    confusion: np.ndarray  # (N, N) share of region i's test fingerprints classified as j
    error_rate: float  # share of all test fingerprints put in a wrong region (neighbour or not)


def simulate_survey(problem: ApecProblem, routers, counts, rng: np.random.Generator,
                    points: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """
    Draw the planned fingerprints: at each region's survey points, one noisy log-distance reading per router.

    Returns (fingerprints (sum n, K) dB, region label per fingerprint).
    """
    if points is None:
        points = [survey_points(problem.region_shapes[i], int(c), rng) for i, c in enumerate(counts)]
    labels = np.repeat(np.arange(problem.num_regions), [len(p) for p in points])
    return _readings(problem, routers, np.concatenate(points), rng), labels


def simulate_actual_loss(problem: ApecProblem, routers, counts, rng: np.random.Generator, *,
                         tests_per_region: int = 200, surveys: int = 1,
                         points: list[np.ndarray] | None = None) -> ActualLoss:
    """
    Simulate the survey and score eq. 12-13 on fresh test fingerprints.

    The test fingerprints are uniform over each region and classified with 1-NN in RSS space. ``surveys``
    independent survey draws are averaged; ``points`` fixes the survey spots.
    """
    n = problem.num_regions
    confusion = np.zeros((n, n))
    for _ in range(surveys):
        train, labels = simulate_survey(problem, routers, counts, rng, points)
        tree = cKDTree(train)
        for i, shape in enumerate(problem.region_shapes):
            test = _readings(problem, routers, sample_in_region(shape, tests_per_region, rng), rng)
            predicted = labels[tree.query(test, k=1)[1]]
            confusion[i] += np.bincount(predicted, minlength=n) / tests_per_region
    confusion /= surveys
    weights = np.zeros((n, n))
    weights[problem.pair_true, problem.pair_other] = problem.pair_weight
    wrong = confusion.sum() - np.trace(confusion)
    return ActualLoss(float((weights * confusion).sum()), confusion, float(wrong / n))


def _readings(problem: ApecProblem, routers, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    sites = problem.sites[np.asarray(routers, dtype=int)]
    beacons = BeaconTensors(torch.as_tensor(sites), torch.eye(len(sites), dtype=torch.float64),
                            torch.full((len(sites),), float(problem.model.tx_power_db), dtype=torch.float64))
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    features = path_features(problem.plan, points, sites, dtype=torch.float64)
    return problem.model.sample(features, beacons, generator).numpy()
