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

"""Machine facts recorded with timed results: what torch dispatches to, and its emulation of a smaller CPU."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import torch

from beacon_sim.machine import describe_machine, fast_bfloat16_cpu, machine_facts

ISAS = {"DEFAULT", "NO AVX", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256", "SVE512"}  # torch's CpuCapability names


def test_facts_are_those_of_this_process():
    facts = machine_facts()
    assert facts["cores"] == os.cpu_count() and facts["threads"] == torch.get_num_threads()
    assert facts["torch_cpu_isa"] in ISAS and facts["torch"] == torch.__version__ and facts["cpu"]
    line = describe_machine(facts)
    assert facts["cpu"] in line and facts["torch_cpu_isa"] in line and f"{facts['threads']} threads" in line


def test_an_avx2_emulation_is_seen_and_recorded():
    """
    An AVX2 emulation is seen and recorded.

    ATEN_CPU_CAPABILITY=avx2 makes torch dispatch to its AVX2 kernels (how an AVX2-only CPU runs); the facts
    say so, with the variable, so a number measured that way is labelled.
    """
    code = "import json; from beacon_sim.machine import machine_facts; print(json.dumps(machine_facts()))"
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                         check=True).stdout
    facts = json.loads(out)
    assert facts["torch_cpu_isa"] in ("AVX2", "DEFAULT")  # DEFAULT on a CPU without AVX2 at all
    assert facts["isa_environment"] == {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
    assert facts["fast_bfloat16"] is False  # whatever this CPU has: the emulated one has no fast bfloat16


def test_auto_precision_follows_the_emulated_cpu(monkeypatch):
    """
    ``--precision auto`` picks float32 under an AVX2 emulation, as on a real AVX2-only CPU.

    Capped to AVX2, oneDNN runs bfloat16 products emulated (slower than float32), so auto must not pick them, even on a
    CPU that has AVX512-BF16.
    """
    from beacon_planner.training import TrainConfig

    for name, value in (("ONEDNN_MAX_CPU_ISA", "AVX2"), ("ONEDNN_MAX_CPU_ISA", "avx512_core"),
                        ("ATEN_CPU_CAPABILITY", "avx2")):
        with monkeypatch.context() as patch:
            patch.setenv(name, value)
            assert fast_bfloat16_cpu() is False, (name, value)
            assert TrainConfig(precision="auto").autocast_dtype() is None, (name, value)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    expected = torch.bfloat16 if fast_bfloat16_cpu() else None
    assert TrainConfig(precision="auto").autocast_dtype() is expected
    assert TrainConfig(precision="float32").autocast_dtype() is None
    assert TrainConfig(precision="bfloat16").autocast_dtype() is torch.bfloat16
