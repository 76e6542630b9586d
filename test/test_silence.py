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


"""Log-distance beacons that should be heard and are not: the silence monitor, alone and behind a stream."""
import numpy as np
import pytest
import torch

from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
from beacon_localizer.silence import SilenceConfig, SilenceMonitor
from beacon_localizer.stream import Incoming, StreamLocalizer
from beacon_sim.errors import ConfigError
from beacon_sim.readings import ReadingSchema
from beacon_sim.scene import load_scene
from beacon_sim.simulator import FieldSimulator, ReceptionConfig
from beacon_sim.trajectory import TrajectoryConfig, plan_trajectory
from localizer_toys import interference_scene, single_torch_thread, write_ble_office  # noqa: F401


@pytest.fixture(scope="module")
def ble(tmp_path_factory):
    """Return the office with a BLE-like profile (3 dB shadowing, a -95 dBm floor) and a 4 x 2 grid of beacons."""
    return load_scene(layout=str(write_ble_office(tmp_path_factory.mktemp("silence"))))


def test_a_beacon_expected_and_unheard_for_long_enough_is_named_and_cleared_by_one_reading(ble):
    monitor = SilenceMonitor(ble, SilenceConfig(seconds=3.0, every=0.5))
    k = ble.rss_length
    near = ble.layout.positions[2]  # right beside beacon 2
    far = np.array([ble.plan.width - 0.5, ble.plan.height - 0.5])  # the far corner: beacon 0 is 25 m and walls away
    mean = ble.model.mean_db(ble.features(far[None]).to(dtype=torch.float64),
                             ble.beacons.to(dtype=torch.float64))[0].numpy()
    np.testing.assert_array_equal(monitor.expected(far), mean >= -95.0 + 2.0 * 3.0)  # floor + 2 sigma, by hand
    assert monitor.expected(near)[2] and not monitor.expected(far)[0]
    others = np.ones(k, dtype=bool)
    others[2] = False
    for step in range(8):  # 0.5 s apart: beacon 2 unheard for 3.5 s of checks, the others heard
        monitor.heard(others, int(step * 0.5e9))
        monitor.advance([(int(step * 0.5e9), near)])
    assert monitor.silent() == [ble.layout.beacon_ids[2]], monitor.unheard_s
    assert monitor.unheard_s[2] == pytest.approx(3.5) and np.all(monitor.unheard_s[others] == 0.0)
    monitor.heard(~others, int(3.6e9))  # one reading of it, even at the floor: alive
    monitor.advance([])
    assert monitor.silent() == []
    for step in range(8, 48):  # 20 s at the far corner without a reading of beacon 0: it is not expected there
        monitor.heard(np.arange(k) != 0, int(step * 0.5e9))
        monitor.advance([(int(step * 0.5e9), far)])
    assert monitor.unheard_s[0] == 0.0 and monitor.silent() == []
    monitor.advance([(int(33.5e9), near)])  # 10 s after the last check, unheard, expected: a gap counts 2 s at most
    assert monitor.unheard_s[0] == pytest.approx(2.0)
    # A batch is placed in time: readings count before the poses stamped at or after them, in any batch size.
    batched = SilenceMonitor(ble, SilenceConfig(seconds=3.0, every=0.5))
    stamps = [int(t * 0.5e9) for t in range(10)]
    for t in stamps:
        batched.heard(others if t < 3e9 else np.ones(k, dtype=bool), t)
    batched.advance([(t, near) for t in stamps])
    assert batched.unheard_s[2] == 0.0 and batched.silent() == []  # heard again at 3 s, before the later poses
    one_by_one = SilenceMonitor(ble, SilenceConfig(seconds=3.0, every=0.5))
    for t in stamps[:6]:
        one_by_one.heard(others, t)
        one_by_one.advance([(t, near)])
    assert one_by_one.unheard_s[2] == pytest.approx(2.5)


def test_a_stream_names_the_dead_ble_beacon_and_no_other(ble):
    labels = ReadingSchema.for_scene(ble).label_list
    path = plan_trajectory(ble.plan, TrajectoryConfig(speed=1.0, waypoints=20, seed=0))
    named = {}
    for dead in ((), ("b3",)):
        sim = FieldSimulator(ble, path, seed=0, reception=ReceptionConfig(publish_mode="per_beacon", detection=0.9,
                                                                          dead=dead))
        stream = StreamLocalizer(build_pipeline(ble, EstimatorConfig()), window_s=1.0, publish_rate=5.0,
                                 silence_s=10.0)
        for k in range(600):  # 60 s at 10 Hz, one message per reading
            tick = sim.tick(0.1 * k)
            stream.process([Incoming([labels[int(s.entries[0])]], s.values,
                                     int(round((0.1 * k + s.offset) * 1e9)) + 1_000_000_000, 0.0)
                            for s in tick.scans])
        named[dead] = stream.silence.silent()
    assert named == {(): [], ("b3",): ["b3"]}, named


def test_silence_is_off_where_it_does_not_apply_and_bad_settings_are_refused(ble):
    assert StreamLocalizer(build_pipeline(interference_scene(), EstimatorConfig())).silence is None
    assert StreamLocalizer(build_pipeline(ble, EstimatorConfig()), silence_s=0.0).silence is None
    with pytest.raises(ConfigError, match="log-distance profile with a sensitivity floor"):
        SilenceMonitor(interference_scene())
    with pytest.raises(ConfigError, match="must be > 0"):
        SilenceMonitor(ble, SilenceConfig(seconds=0.0))
