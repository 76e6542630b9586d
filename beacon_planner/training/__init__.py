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
Training a neural localizer, jointly with a soft beacon placement (Schaff et al.) or for a fixed layout.

Joint objective (Schaff et al.), over training locations v sampled uniformly in free space::

    I_l = softmax(alpha_t * w_l)                        w_l in R^(C+1): option 0 = no beacon, option c = channel c
    s   ~ InterferenceModel.sample(v; assignment I[:, 1:])     fresh phases and noise for every sample
    L   = mean ||v - f_theta(s)||^2 / D^2 + lambda_t * R,   R = mean_l (1 - I_l0)  (or the sum: the expected count)

D is the floor's larger side: the paper's maps are 1 unit wide, so its lambda values keep their meaning on a floor
in metres (without D, a 30 m floor's squared errors outweigh any beacon penalty by ~900x and nothing is pruned).

On a log-distance profile (beyond the paper) a site is one entry of a masked network, not a channel::

    p_l = sigmoid(alpha_t (w_l1 - w_l0) + log 8)        P(a beacon at site l), prior 8/9 at any temperature
    m_rl ~ Bernoulli(p_l)                               the site's reading present in reading r
    L   = mean ||v - f_theta(s, m)||^2 / D^2 + lambda_t mean_l p_l,  d/dw by the score function for m

(:meth:`~beacon_planner.training.pool.SiteWeights.sample_presence`); after hardening the network trains on the
layout's presence mask and is restricted to its sites for ``model.pt``.

Schedules are functions of the budget fraction f in [0, 1] (iterations done / iteration budget, or seconds spent /
time budget), so a short run follows the same course as a long one:

* temperature alpha(f) = alpha0 * (1 + growth * f^2). The paper writes alpha_t = alpha0 (1 + gamma t^2); with T
  iterations gamma = growth / T^2 (the authors' code: growth 125 over T = 1e6, i.e. gamma = 1.25e-10).
* regularizer weight lambda(f) = lambda0 * decay^(periods * f) (paper: 0.2, decay 0.25 every 100k of 1e6 iterations,
  so periods = 10), or a fixed lambda.
* for f >= hard_fraction (paper: 0.9; ours 0.3, or 0.1 for an interference plan with a beacon cap whose steps run in
  float32 on a CPU: ``joint.default_split``) the layout is frozen to its argmax and the localizer alone is trained on
  it.
* layout search (beyond the paper, ``search_fraction`` of the budget right after hardening; ours 0.4, or 0.8 with the
  freeze at 0.1; the paper's recipe 0): the argmax layout is improved by a greedy local search scored by the grid-Bayes
  estimator (:mod:`beacon_planner.layout_search`) before the localizer trains on it. Measured on Map 1 (15 minutes on
  one core, at most 25 beacons, three seeds): the search takes the layout's bayes score from 0.053-0.060 to 0.029-0.033
  and the final network's RMSE is 0.029-0.030, against 0.041-0.045 with the paper's recipe in the same time. The search
  is checkpointed like the training (:class:`~beacon_planner.layout_search.SearchState`): ``--resume`` after Ctrl-C or a
  crash continues it where it stood (with an iteration budget: the same moves and scores as a run that never stopped).
  With a wall-clock budget the share is settled after the layout freezes, from the rate of its first 200 steps on the
  frozen layout: where steps are slow (a CPU without fast bfloat16), the search hands budget to the final training, down
  to half its share, so that the network gets ~20k steps on the searched layout (``Trainer.adapted_search_fraction``).
* learning rate: constant, then (``fast`` profile) a cosine decay to 5 % over the hard phase.

Training matmuls run under a bfloat16 autocast where the hardware makes that fast (``TrainConfig.precision``);
evaluation, calibration and the ``net`` estimator run in float32.

The expensive geometry (distances and wall crossings from every training location to every candidate site, turned into
the model's noise-free path terms) is computed once for a pool of locations (:class:`SamplePool`); each step draws a
batch from the pool and fresh phases and noise. Every random draw comes from one ``torch.Generator`` seeded by the
run's seed: with an iteration budget the same seed gives the same numbers; a wall-clock budget stops at a
machine-dependent iteration.

Modules: :mod:`~beacon_planner.training.schedules` (temperature, regularizer weight, budget),
:mod:`~.config` (training profiles, :class:`TrainConfig`, checkpoint constants), :mod:`~.pool` (the sample pool, the
site weights, masks of absent and dead beacons), :mod:`~.interrupt` (Ctrl-C between steps), :mod:`~.trainer`
(:class:`Trainer`: the loop, evaluation rows, checkpoints) and :mod:`~.outputs` (calibrated model, held-out RMSE,
training record, CSV and plot). This package re-exports their public names.
"""
from __future__ import annotations

from beacon_sim.propagation import one_hot  # re-exported: callers import it from here

from .config import (CHECKPOINT_COST_FACTOR, CHECKPOINT_FORMAT, CHECKPOINT_SECONDS, PROFILES, TrainConfig,
                     TrainingProfile)
from .outputs import (PRESENCE_FRACTIONS, SENSOR_STEP, finish_model, heldout_set, plot_training, precision_name,
                      presence_masks, rmse, training_record, write_history_csv)
from .pool import SamplePool, SiteWeights, beacon_dropout, build_pool, random_presence
from .schedules import Budget, RegSchedule, TemperatureSchedule
from .trainer import ROBUST_ROWS, Trainer, TrainingRow

__all__ = ["CHECKPOINT_COST_FACTOR", "CHECKPOINT_FORMAT", "CHECKPOINT_SECONDS", "PRESENCE_FRACTIONS", "PROFILES",
           "ROBUST_ROWS", "SENSOR_STEP", "Budget", "RegSchedule", "SamplePool", "SiteWeights", "TemperatureSchedule",
           "TrainConfig", "Trainer", "TrainingProfile", "TrainingRow", "beacon_dropout", "build_pool", "finish_model",
           "heldout_set", "one_hot", "plot_training", "precision_name", "presence_masks", "random_presence", "rmse",
           "training_record",
           "write_history_csv"]
