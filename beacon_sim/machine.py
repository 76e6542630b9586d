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
What machine a number came from: CPU model, the instruction set torch runs its kernels with, threads, device.

Two planner runs of the same budget on two CPUs are not comparable (a CPU with AMX / AVX512-BF16 trains about 3x
more steps per minute in bfloat16 than an AVX2-only one in float32), so every timed result records these facts.
The instruction set is what torch *uses*: ``ATEN_CPU_CAPABILITY=avx2`` (with ``ONEDNN_MAX_CPU_ISA=AVX2`` and
``MKL_ENABLE_INSTRUCTIONS=AVX2``) makes a bigger CPU behave like an AVX2-only one, and those variables are recorded.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

ISA_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS")


def cpu_model() -> str:
    """Return the CPU's model name (``/proc/cpuinfo``), else what the platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# oneDNN's instruction-set levels below AVX512_CORE_BF16 (``ONEDNN_MAX_CPU_ISA``): with one of them, bfloat16
# products run emulated, slower than float32.
SLOW_BF16_ONEDNN_ISAS = frozenset({"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE",
                                   "AVX512_CORE_VNNI"})


def fast_bfloat16_cpu() -> bool:
    """
    Return whether bfloat16 matrix products are fast here (AMX tiles or AVX512-BF16), as torch runs them.

    False also where the ISA variables cap torch below those instructions (``ONEDNN_MAX_CPU_ISA=AVX2``,
    ``ATEN_CPU_CAPABILITY=avx2``): an emulated AVX2-only CPU then picks float32, as a real one would.
    """
    if os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper() in SLOW_BF16_ONEDNN_ISAS:
        return False
    if os.environ.get("ATEN_CPU_CAPABILITY", "").strip().lower() in ("default", "avx2"):
        return False
    return any(getattr(torch.cpu, name, lambda: False)() for name in ("_is_amx_tile_supported",
                                                                      "_is_avx512_bf16_supported"))


def machine_facts(device: str = "cpu") -> dict:
    """
    Return the machine's facts as plain data for a results file.

    The facts are cpu, cores, torch version, the ISA torch dispatches to, fast bf16, threads, the ISA environment
    variables that are set, and the CUDA device name when ``device`` is one.
    """
    # torch as a plain str: torch.load(weights_only=True) refuses a TorchVersion
    facts = {"cpu": cpu_model(), "cores": os.cpu_count(), "torch": str(torch.__version__),
             "torch_cpu_isa": str(torch.backends.cpu.get_cpu_capability()), "fast_bfloat16": fast_bfloat16_cpu(),
             "threads": torch.get_num_threads(), "device": str(device),
             "isa_environment": {k: os.environ[k] for k in ISA_VARIABLES if k in os.environ}}
    if torch.device(device).type == "cuda" and torch.cuda.is_available():
        facts["cuda_device"] = torch.cuda.get_device_name(torch.device(device))
    return facts


def describe_machine(facts: dict) -> str:
    """One line: ``AMD EPYC 7B13, torch ISA AVX2, no fast bfloat16, 2 threads``."""
    isa_env = ", ".join(f"{k}={v}" for k, v in facts.get("isa_environment", {}).items())
    return (f"{facts['cpu']}, torch ISA {facts['torch_cpu_isa']}, "
            f"{'fast' if facts['fast_bfloat16'] else 'no fast'} bfloat16, {facts['threads']} threads"
            + (f" ({isa_env})" if isa_env else "") + (f", {facts['cuda_device']}" if "cuda_device" in facts else ""))


def release_free_memory() -> None:
    """
    Give the C heap's free pages back to the system (glibc ``malloc_trim``; a no-op elsewhere).

    A build that allocates and frees many tens-of-MB arrays in turn (a large floor's tables, chunk by chunk) leaves
    them as free heap that glibc keeps: measured on a 240 m floor, 0.3 GB of the build's peak was such garbage.
    """
    global _LIBC
    if _LIBC is None:
        import ctypes
        import ctypes.util
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC = None
