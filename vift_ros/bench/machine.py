"""Machine facts of a benchmark run: CPU model and the flags that matter, threads, torch, and the GEMM peak.

Every figure of ``vift_bench`` is set against the peak measured in the same run (``gemm_gflops``): a square matrix
product in fp32, in bf16 where the CPU computes it natively (AMX / AVX512-BF16) or on CUDA, and in int8 through
OpenVINO (the int8 encoder's runtime) where it is installed. On a 2-core
machine shared with other jobs the absolute numbers move from run to run; the ratios measured in one run move less.
"""
from __future__ import annotations

import os
import platform
import statistics
import threading
import time

import torch

from vift_ros.engines.precision import ISA_LIMITS, cpu_info, resolve_precision


def in_worker_thread(function, *args, **kwargs):
    """``function(*args, **kwargs)`` on a new thread (its exception re-raised here): torch timings are taken on a
    worker thread, as the node runs its engine. On the loaded 2-core machine the same convolutions on the main
    thread's OpenMP team were measured up to 6 times slower than on a worker thread (GEMMs were not affected)."""
    result: dict = {}

    def work() -> None:
        try:
            result['value'] = function(*args, **kwargs)
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
            result['error'] = err

    worker = threading.Thread(target=work, name='vift_bench_worker')
    worker.start()
    worker.join()
    if 'error' in result:
        raise result['error']
    return result['value']


def synchronize(device: torch.device) -> None:
    if device.type == 'cuda':
        torch.cuda.synchronize(device)


def gemm_gflops(dtype: torch.dtype, size: int = 4096, repeats: int = 5, device: torch.device | str = 'cpu') -> float:
    """GFLOP/s of ``torch.mm`` of two ``size`` x ``size`` matrices of ``dtype`` (2 size^3 FLOPs each), the median of
    ``repeats`` timed products after one untimed."""
    device = torch.device(device)
    generator = torch.Generator().manual_seed(0)
    a = torch.rand(size, size, generator=generator).to(device=device, dtype=dtype)
    b = torch.rand(size, size, generator=generator).to(device=device, dtype=dtype)
    out = torch.empty(size, size, device=device, dtype=dtype)
    torch.mm(a, b, out=out)
    times = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        synchronize(device)
        times.append(time.perf_counter() - start)
    return 2.0 * size ** 3 / statistics.median(times) / 1e9


def bf16_measurable(device: torch.device) -> bool:
    """Whether the bf16 peak is worth measuring: native bf16 on this CPU (or CUDA device)."""
    if device.type == 'cuda':
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return cpu_info().native_bf16


def gemm_peaks(device: torch.device, gemm_size: int = 4096, repeats: int = 5) -> dict:
    """``{'fp32': GFLOP/s, 'bf16': GFLOP/s or None (no native bf16), 'int8': GOP/s or None}`` measured now: torch
    matrix products (:func:`gemm_gflops`) and the int8 encoder's runtime's
    (:func:`~vift_ros.engines.int8.int8_gemm_gops`; None on CUDA or without OpenVINO / NNCF)."""
    from vift_ros.engines.int8 import int8_gemm_gops, int8_missing

    int8 = device.type == 'cpu' and not int8_missing()
    return {'fp32': in_worker_thread(gemm_gflops, torch.float32, gemm_size, repeats, device),
            'bf16': in_worker_thread(gemm_gflops, torch.bfloat16, gemm_size, repeats, device)
            if bf16_measurable(device) else None,
            'int8': in_worker_thread(int8_gemm_gops, gemm_size, repeats) if int8 else None}


def machine_info(device: torch.device | str = 'cpu', gemm_size: int = 4096, repeats: int = 5) -> dict:
    """The ``machine`` block of the ``vift_bench`` JSON (``gemm_gflops`` measured now)."""
    device = torch.device(device)
    cpu = cpu_info()
    auto = resolve_precision('auto', device)
    info = {
        'cpu': cpu.model, 'flags': cpu.reported_flags(), 'torch_cpu_capability': cpu.capability,
        'threads': torch.get_num_threads(), 'cpu_count': os.cpu_count(), 'torch': torch.__version__,
        'python': platform.python_version(), 'device': str(device),
        'cuda': torch.cuda.get_device_name(device) if device.type == 'cuda' else None,
        'auto_precision': {'precision': auto.name, 'reason': auto.reason},
        'load_average_start': list(os.getloadavg()) if hasattr(os, 'getloadavg') else None,
        'gemm_size': gemm_size,
        'isa_limit': {name: os.environ[name] for name in ISA_LIMITS if name in os.environ} or None,
    }
    info['gemm_gflops'] = peaks = gemm_peaks(device, gemm_size, repeats)
    if peaks['bf16'] is None:
        info['gemm_gflops_note'] = f'bf16 not measured: {auto.reason}'
    return info


__all__ = ['bf16_measurable', 'gemm_gflops', 'gemm_peaks', 'in_worker_thread', 'machine_info', 'synchronize']
