"""``vift_bench``'s library (no rclpy: the node runs as child processes): machine facts and the GEMM peak
(``machine``), the models and engine timings (``timing``), the node end to end over DDS (``node``), the image encoder
forms tried (``variants``), one run (``suite.run_bench``) and its Markdown (``report``).

JSON layout: ``{"machine": {"cpu", "flags": {avx2, avx512f, avx512_bf16, amx_bf16}, "threads", "torch",
"gemm_gflops": {"fp32", "bf16", "int8"}, ...}, "models": {"<model>": {"<precision>": {"encoder_ms": {"median", "p95"},
"push_ms": {...}, "engine_fps", "node_fps", "node_latency_ms": {"p50", "p95", "max"}, "node_rss_mb": {"after_warmup",
"after_run"}, "flops_per_frame", "encoder_vs_peak", "node_vs_engine", ...}}}, "variants", "long_run", "realtime",
"skipped"}``; a model or precision not measured holds ``{"skipped": reason}``. With the node runs, ``push_ms`` pools
the pushes timed before the node and before each of its rounds (each run's own: ``push_ms_before_node``,
``push_ms_rounds``), ``node_fps`` is the median of the rounds (``node_fps_rounds``) and ``node_vs_engine`` the
median of each round's ratio to the engine timed just before it (``node_vs_engine_rounds``);
``gemm_gflops`` is the higher of the peaks measured at the start and at the end (``gemm_gflops_start``, ``_end``).
"""
from vift_ros.bench.report import format_report
from vift_ros.bench.suite import BenchOptions, run_bench

__all__ = ['BenchOptions', 'format_report', 'run_bench']
