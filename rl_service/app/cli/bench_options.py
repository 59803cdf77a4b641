"""The ``navrl bench`` subcommand's options: which benchmark, and each benchmark's knobs.

One subcommand runs every benchmark (:func:`rl_service.app.cli.bench._cmd_bench`); an
option's help names the benchmarks that read it (``(load)``, ``(learn, loop)``, ...).

Offers:
    add_bench.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rl_service.app.cli import bench
from rl_service.app.cli.checks import positive_int
from rl_service.app.cli.options import add_config_args, int_list

__all__ = ["add_bench"]


def add_bench(sub: argparse._SubParsersAction) -> None:
    """Add ``navrl bench`` to the subcommands ``sub`` (of :func:`.parser.build_parser`)."""
    p = sub.add_parser("bench", help="performance benchmarks (JSON out)")
    p.add_argument(
        "which",
        choices=["rvq", "sim", "infer", "e2e", "learn", "loop", "load", "soak", "chaos"],
        help="rvq: tokenizer precision and speed; sim: decisions/s of one scene; infer: the "
        "policy's decisions/s; e2e: the fleet end to end; learn: GRPO vs placebo on a probe "
        "task; loop: episodes trained per second, synchronous vs asynchronous; load: many "
        "synthetic workers against one server; soak: a fleet's resources over time; chaos: "
        "a fleet under seeded random faults, invariants checked",
    )
    p.add_argument(
        "--workers",
        type=int_list,
        default=None,
        help="(load) comma-separated synthetic worker counts, one run each (default 64,256)",
    )
    p.add_argument(
        "--duration", type=float, default=30.0, help="(load) seconds of each run (default 30)"
    )
    p.add_argument(
        "--think-ms", type=float, default=0.0, help="(load) a worker's pause per decision, ms"
    )
    p.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="(soak, chaos) minutes of the run (default: soak 60, chaos 20)",
    )
    p.add_argument("--json", action="store_true", help="print the JSON report to stdout")
    p.add_argument("--out", type=Path, default=None, help="also write the report here")
    p.add_argument("--train", type=positive_int, default=100_000, help="training chunks (rvq)")
    p.add_argument("--test", type=positive_int, default=10_000, help="held-out chunks (rvq)")
    p.add_argument("--seed", type=int, default=0, help="random seed (rvq, learn, chaos)")
    p.add_argument("--episodes", type=positive_int, default=4, help="episodes per scene (sim)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default=None, help="(infer)")
    p.add_argument(
        "--hf",
        action="append",
        default=[],
        choices=["tiny", "2b-shape", "config"],
        help="(infer, repeatable) also time a Hugging Face model: tiny, 2b-shape (random "
        "weights of Qwen3-VL-2B's shape) or config (policy.hf.path; the default with "
        "--set policy.backend=hf)",
    )
    p.add_argument(
        "--max-row-s",
        type=float,
        default=120.0,
        help="(infer) skip an HF batch size predicted to take longer than this per step (s)",
    )
    p.add_argument(
        "--server-path",
        action="store_true",
        help="(infer) also time the HF models through the inference server's request handling",
    )
    p.add_argument("--placebo", action="store_true", help="the placebo arm alone (learn)")
    p.add_argument(
        "--budget-s", type=float, default=600.0, help="wall-clock budget of each arm (learn)"
    )
    p.add_argument(
        "--root", type=Path, default=None, help="run folders (learn, loop, load, soak, chaos)"
    )
    p.add_argument(
        "--max-staleness",
        type=int_list,
        default=None,
        help="(learn, loop) comma-separated learner.max_staleness values: learn runs a GRPO and "
        "a placebo arm for each, loop one arm each (default 0,1), one after the other",
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        default=None,
        help="(learn) training seeds (learner.seed 0..N-1): every --max-staleness value's "
        "pair once per seed, the order rotated per seed; means and SEs over the seeds",
    )
    p.add_argument(
        "--placebo-seeds",
        type=int,
        default=None,
        help="(learn, with --seeds) the placebo arms of the first K seeds only (default all)",
    )
    add_config_args(p)
    p.set_defaults(func=bench._cmd_bench)
