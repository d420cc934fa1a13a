"""Numeric precision of the VIFT engine (``fp32`` | ``bf16`` | ``int8`` | ``auto``) and the bf16 form of the image
encoder. ``int8``: the image encoder quantized and run by OpenVINO (:mod:`vift_ros.engines.int8`) where OpenVINO
and NNCF are installed and the device is the CPU, else fp32 with the reason.

``auto`` on a CPU for which ``vift_bench`` saved a measured table (:func:`save_measured`: the paper-size encoder's
median time per precision, keyed by :func:`machine_key`, in :func:`table_path`) picks the fastest precision of that
table that runs here (bf16 only where native, int8 only with OpenVINO and NNCF). Without a table it picks bf16
where the hardware computes it natively: a CPU with AMX-BF16 or AVX512-BF16 (``/proc/cpuinfo`` flags ``amx_bf16`` /
``avx512_bf16``), or a CUDA device that supports it; anywhere else fp32. :attr:`Precision.reason` says which rule
and why (an AVX2-only CPU would emulate bf16 and run slower than fp32).

bf16 applies to the image encoder only, which holds nearly all the FLOPs (15.5 GFLOP per pair at paper size against
about 0.25 GFLOP for the pose transformer over a window). :class:`FoldedImageEncoder` is an inference copy of it:
every BatchNorm folded into its convolution (eval mode: exact up to rounding), channels_last (NHWC) memory format,
and where oneDNN runs them its weights prepacked once into oneDNN's blocked format, each convolution fused with its
LeakyReLU (``vift_ros.engines.onednn``), so that no call re-lays out the weights or the activations. In bf16
(weights and activations) every convolution runs on AMX / AVX512-BF16; the engine's fp32 uses the same form in fp32
where oneDNN prepacks (the model's own modules elsewhere). Its latent is returned in float32. The inertial encoder
(the IMU needs float32's mantissa: gravity is 9.81 m/s^2 against changes of mm/s^2) and the pose transformer stay
float32, and poses are float64. What was measured to pick these forms (autocast, unfolded BatchNorm, torch.compile,
...): ``vift_bench`` (``vift_ros.bench.variants``) and the README.

The inertial filter (``InertialFilter``, the packaged default) is not a network: it always runs in float64, and
``make_engine`` says so when bf16 is asked for it.
"""
from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from vift_ros.engines.int8 import Int8ImageEncoder, Int8Recipe
from vift_ros.engines.onednn import PrepackedEncoder, prepack_supported

PRECISIONS = ('fp32', 'bf16', 'int8', 'auto')
BF16_CPU_FLAGS = ('amx_bf16', 'avx512_bf16')  # native bf16 dot products (AMX tiles, AVX512 VDPBF16PS)
REPORTED_FLAGS = ('avx2', 'avx512f', 'avx512_bf16', 'amx_bf16')
# Instruction-set limits, where set: oneDNN's (torch's convolutions), OpenVINO's CPU plugin's (it needs the same value
# as oneDNN's, else its int8 convolutions fail to initialise) and MKL's (torch's GEMM). ONEDNN_MAX_CPU_ISA=AVX2
# OV_CPU_MAX_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 runs an AVX2-only CPU's code paths on a newer one.
ISA_LIMITS = ('ONEDNN_MAX_CPU_ISA', 'OV_CPU_MAX_ISA', 'MKL_ENABLE_INSTRUCTIONS')
CPUINFO = Path('/proc/cpuinfo')
TABLE_ENV = 'VIFT_ROS_PRECISION_TABLE'  # the measured table's path, if not the default


@dataclass(frozen=True)
class CpuInfo:
    """The CPU model name, its flags (``/proc/cpuinfo``) and torch's CPU capability (``DEFAULT``, ``AVX2``,
    ``AVX512``)."""

    model: str
    flags: frozenset[str]
    capability: str
    isa_limit: str | None = None  # ONEDNN_MAX_CPU_ISA, where set: oneDNN uses nothing above it

    @property
    def bf16_flags(self) -> list[str]:
        """The flags of :data:`BF16_CPU_FLAGS` this CPU has and oneDNN may use (none under an instruction-set limit
        below bf16, e.g. ``ONEDNN_MAX_CPU_ISA=AVX2``)."""
        limit = (self.isa_limit or '').upper()
        if limit and limit != 'ALL' and 'BF16' not in limit and 'AMX' not in limit:
            return []
        return [flag for flag in BF16_CPU_FLAGS if flag in self.flags]

    @property
    def native_bf16(self) -> bool:
        return bool(self.bf16_flags)

    def reported_flags(self) -> dict[str, bool]:
        """``{flag: present}`` for the flags that matter here (:data:`REPORTED_FLAGS`)."""
        return {flag: flag in self.flags for flag in REPORTED_FLAGS}


def cpu_info(path: str | os.PathLike = CPUINFO) -> CpuInfo:
    """What :func:`resolve_precision` decides on. Without a readable ``/proc/cpuinfo`` (not Linux) the flags are
    empty, so ``auto`` picks fp32."""
    model, flags = 'unknown', frozenset()
    try:
        text = Path(path).read_text(errors='replace')
    except OSError:
        text = ''
    for line in text.splitlines():
        key, _, value = line.partition(':')
        key = key.strip()
        if key == 'model name' and model == 'unknown':
            model = value.strip()
        elif key in ('flags', 'Features') and not flags:  # x86 / ARM spelling
            flags = frozenset(value.split())
    try:
        capability = str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # noqa: BLE001 - an informative field only
        capability = 'unknown'
    return CpuInfo(model, flags, capability, os.environ.get('ONEDNN_MAX_CPU_ISA'))


@dataclass(frozen=True)
class Precision:
    """A resolved precision: ``name`` 'fp32', 'bf16' or 'int8' (the image encoder's), what was ``requested`` and the
    ``reason`` (logged by the node and printed by ``vift_bench``)."""

    name: str
    requested: str
    reason: str

    @property
    def dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.name == 'bf16' else torch.float32


def home_relative(path: str | os.PathLike) -> str:
    """``path`` as ``~/...`` when it lies under the home folder (what logs and results show), else as it is."""
    try:
        return '~/' + str(Path(path).resolve().relative_to(Path.home().resolve()))
    except ValueError:
        return str(path)


def table_path() -> Path:
    """Where ``vift_bench`` saves the measured precision table: ``$VIFT_ROS_PRECISION_TABLE``, else
    ``$XDG_CACHE_HOME/vift_ros/precision_table.json`` (``~/.cache`` by default)."""
    if os.environ.get(TABLE_ENV):
        return Path(os.environ[TABLE_ENV])
    cache = Path(os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache')
    return cache / 'vift_ros' / 'precision_table.json'


def machine_key(cpu: CpuInfo | None = None) -> str:
    """What a measured table is valid for: the CPU model and flags that matter, instruction-set limits, torch."""
    cpu = cpu or cpu_info()
    flags = ','.join(flag for flag, present in cpu.reported_flags().items() if present) or 'none'
    values = {**{name: os.environ.get(name) for name in ISA_LIMITS}, 'ONEDNN_MAX_CPU_ISA': cpu.isa_limit}
    limits = ','.join(f'{name}={value}' for name, value in values.items() if value) or 'none'
    return f'{cpu.model} | {flags} | isa limit {limits} | torch {torch.__version__}'


def save_measured(encoder_ms: dict[str, float], command: str, cpu: CpuInfo | None = None) -> Path:
    """Record the paper-size encoder's median time (ms) per precision measured on this machine (``vift_bench``),
    replacing this machine's earlier entry; the file is written whole (a temporary file renamed over it)."""
    path = table_path()
    try:
        table = json.loads(path.read_text())
    except (OSError, ValueError):
        table = {}
    table[machine_key(cpu)] = {'encoder_ms': {k: float(v) for k, v in encoder_ms.items()}, 'command': command}
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + '.partial')
    partial.write_text(json.dumps(table, indent=1, sort_keys=True) + '\n')
    partial.replace(path)
    return path


def measured_encoder_ms(cpu: CpuInfo | None = None) -> dict[str, float] | None:
    """This machine's entry of the measured table (precision -> encoder ms), or None (no table, no entry, or a file
    that cannot be read)."""
    try:
        entry = json.loads(table_path().read_text()).get(machine_key(cpu))
        return {str(k): float(v) for k, v in entry['encoder_ms'].items()} if entry else None
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def check_precision(value: str) -> str:
    """``value`` if it is one of :data:`PRECISIONS`, else ValueError naming the choices."""
    if value not in PRECISIONS:
        raise ValueError(f'precision {value!r}: expected one of {" | ".join(PRECISIONS)}')
    return value


def resolve_precision(requested: str | Precision, device: str | torch.device = 'cpu',
                      cpu: CpuInfo | None = None) -> Precision:
    """``fp32`` / ``bf16`` as asked, ``auto`` by the hardware (module docstring); ``cpu`` defaults to
    :func:`cpu_info`. An explicit bf16 on hardware without native bf16 is honoured, with a reason that says it will be
    slow."""
    if isinstance(requested, Precision):
        return requested
    check_precision(requested)
    device = torch.device(device)
    if requested == 'int8':
        return _int8(device)
    if device.type == 'cuda':
        supported = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        where = f'CUDA device {torch.cuda.get_device_name(device) if torch.cuda.is_available() else "(none)"}'
        if requested == 'fp32':
            return Precision('fp32', requested, f'fp32 as requested ({where})')
        if requested == 'bf16':
            note = '' if supported else ', which does not support bf16 natively: expect it slow'
            return Precision('bf16', requested, f'bf16 as requested ({where}{note})')
        if supported:
            return Precision('bf16', requested, f'auto -> bf16: the {where} supports bf16')
        return Precision('fp32', requested, f'auto -> fp32: the {where} does not support bf16')
    cpu = cpu or cpu_info()
    native = cpu.bf16_flags
    if requested == 'fp32':
        return Precision('fp32', requested, 'fp32 as requested')
    if requested == 'bf16':
        if native:
            return Precision('bf16', requested, f'bf16 as requested (the CPU has {", ".join(native)})')
        neither = ' nor '.join(BF16_CPU_FLAGS)
        return Precision('bf16', requested, f'bf16 as requested, but the CPU has neither {neither} (torch CPU '
                                            f'capability {cpu.capability}): bf16 is emulated there, slower than fp32')
    measured = _by_measurement(cpu)
    if measured is not None:
        return measured
    untimed = ' (no vift_bench table for this CPU: run vift_bench to let auto choose by measurement)'
    if native:
        return Precision('bf16', requested, f'auto -> bf16: the CPU has {", ".join(native)}{untimed}')
    return Precision('fp32', requested, f'auto -> fp32: the CPU has neither {" nor ".join(BF16_CPU_FLAGS)} (torch CPU '
                                        f'capability {cpu.capability}), so bf16 would be emulated and slower than '
                                        f'fp32{untimed}')


def _by_measurement(cpu: CpuInfo) -> Precision | None:
    """``auto`` from this CPU's measured table: the fastest precision that runs here, or None without a table."""
    from vift_ros.engines.int8 import int8_missing

    times = measured_encoder_ms(cpu)
    if not times:
        return None
    runs = {'fp32': True, 'bf16': cpu.native_bf16, 'int8': not int8_missing()}
    usable = {name: ms for name, ms in times.items() if runs.get(name)}
    if not usable:
        return None
    best = min(usable, key=usable.get)
    shown = ', '.join(f'{name} {ms:.1f} ms' for name, ms in sorted(usable.items(), key=lambda item: item[1]))
    return Precision(best, 'auto', f'auto -> {best}: the fastest paper-size image encoder vift_bench measured on this '
                                   f'CPU ({shown}; {home_relative(table_path())})')


def _int8(device: torch.device) -> Precision:
    """int8 where it can run (OpenVINO and NNCF installed, a CPU device), else fp32 and why."""
    from vift_ros.engines.int8 import int8_missing

    if device.type != 'cpu':
        return Precision('fp32', 'int8', f'int8 runs on the CPU only (OpenVINO), not on {device}: fp32')
    missing = int8_missing()
    if missing:
        return Precision('fp32', 'int8', f'int8 needs {" and ".join(missing)} (pip install -r requirements-pip.txt): '
                                         'fp32')
    return Precision('int8', 'int8', 'int8 as requested (the image encoder quantized by NNCF on rendered frames, '
                                     'run by OpenVINO)')


def fold_conv_bn(block: nn.Sequential) -> nn.Sequential:
    """A ``Conv2d -> BatchNorm2d -> activation -> Dropout`` block (eval mode) as ``Conv2d (BatchNorm folded into its
    weight and bias) -> activation``; a new module, the block is left as it is."""
    conv, norm, *rest = block
    if not isinstance(conv, nn.Conv2d) or not isinstance(norm, nn.BatchNorm2d):
        raise TypeError(f'expected Conv2d -> BatchNorm2d -> ..., got {[type(m).__name__ for m in block]}')
    folded = torch.nn.utils.fusion.fuse_conv_bn_eval(conv.eval(), norm.eval())
    return nn.Sequential(folded, *(copy.deepcopy(m) for m in rest if not isinstance(m, nn.Dropout)))


class FoldedImageEncoder(nn.Module):
    """An inference copy of VIFT's image encoder (``ImageEncoder`` / ``FeatureNet``): BatchNorm folded, in ``dtype``,
    optionally channels_last. ``forward(pair (B, 6, H, W))`` -> visual latent (B, visual_dim) in float32. After
    :meth:`prepack` (on the device it stays on) it runs on prepacked oneDNN primitives
    (``vift_ros.engines.onednn``)."""

    def __init__(self, encoder: nn.Module, dtype: torch.dtype = torch.bfloat16, channels_last: bool = True) -> None:
        super().__init__()
        from vift_ros.model.vift import IMAGE_LAYERS

        self.dtype = dtype
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.convs = nn.Sequential(*(fold_conv_bn(getattr(encoder, name)) for name, *_ in IMAGE_LAYERS))
        self.head = copy.deepcopy(encoder.visual_head)
        self.to(dtype).to(memory_format=self.memory_format).eval()
        self.prepacked: PrepackedEncoder | None = None

    def prepack(self, height: int, width: int) -> 'FoldedImageEncoder':
        """Run on prepacked oneDNN primitives for (1, 6, ``height``, ``width``) pairs where
        :func:`prepack_supported` (else as before); returns self. The modules' own weights are then released
        (the packed copies replace them), so the module can no longer be moved or saved."""
        device = self.head.weight.device
        if self.memory_format == torch.channels_last and prepack_supported(self.dtype, device):
            self.prepacked = PrepackedEncoder(self.convs, self.head, height, width)
            self.convs = self.head = None
        return self

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        pair = pair.to(self.dtype, memory_format=self.memory_format)
        if self.prepacked is not None:
            return self.prepacked(pair).float()
        return self.head(self.convs(pair).flatten(1)).float()


def engine_image_encoder(model: nn.Module, precision: Precision, device: torch.device,
                         int8_recipe: Int8Recipe | None = None):
    """The image encoder the engine runs for ``precision``: the BatchNorm-folded copy of the model's (its
    ``feature_net``) in bf16, or in fp32 (the same within 1e-7, and faster: ``vift_bench``'s encoder forms), on
    prepacked oneDNN primitives where they run; for fp32 where they do not, ``None``: the model's own modules; for
    int8 that copy quantized and run by OpenVINO (:class:`vift_ros.engines.int8.Int8ImageEncoder`, quantized by
    ``int8_recipe``, a :class:`vift_ros.engines.int8.Int8Recipe`; None: the default one)."""
    if precision.name == 'int8':
        folded = FoldedImageEncoder(model.feature_net, torch.float32, channels_last=False)
        return Int8ImageEncoder(folded, model.config.img_h, model.config.img_w, torch.get_num_threads(), int8_recipe)
    if precision.dtype == torch.float32 and not prepack_supported(torch.float32, device):
        return None
    encoder = FoldedImageEncoder(model.feature_net, precision.dtype, channels_last=True).to(device)
    return encoder.prepack(model.config.img_h, model.config.img_w)


FILTER_PRECISION = 'fp64'


def filter_precision(requested: str) -> Precision:
    """What the inertial filter runs in for any ``precision`` asked: float64, and why."""
    check_precision(requested)
    note = '' if requested == 'fp32' else f' (precision {requested} does not apply: no network runs in it)'
    return Precision(FILTER_PRECISION, requested, f'the inertial filter is not a network: it runs in float64{note}')


__all__ = ['BF16_CPU_FLAGS', 'FILTER_PRECISION', 'ISA_LIMITS', 'PRECISIONS', 'REPORTED_FLAGS', 'CpuInfo',
           'FoldedImageEncoder',
           'Precision', 'check_precision', 'cpu_info', 'engine_image_encoder', 'filter_precision', 'fold_conv_bn',
           'home_relative', 'resolve_precision']
