"""Learned cues for the inertial filter: constraint noise, forward speed with its uncertainty, a stop detector.

Only what physics cannot see is learned: how much the car violates the non-holonomic constraint right now
(``sigma_lat``, ``sigma_up``), how fast it goes (``speed``, ``speed_sigma``; the filter still integrates the
accelerometer, the learned speed is one more measurement) and whether it stands still (``p_stop``).

Input: the causal IMU history the engine keeps (the last ``WINDOW`` intervals, 10 rows each, plus the newest
endpoint), summarised into fixed features (:func:`features`: means and spreads of the newest interval and of the
window, log band energies of the window's spectrum, the centripetal speed cue ``a_y w_z / w_z^2``). A small MLP
(:class:`CueNet`) maps them to the five outputs. Training (:func:`train`) uses ground-truth labels of the training
sequences only (speed, lateral / vertical velocity in the IMU axes, stopped = moves < 0.05 m per frame); Gaussian
negative log-likelihoods for the speed and the constraint residuals, cross-entropy for the stop flag. Resumable:
the state is saved every ``save_every`` epochs and a rerun with the same ``work`` folder continues.

Inference (:class:`LearnedCues`) is plain numpy on the saved weights (no torch needed at run time).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vift_ros.geometry import R_CAM_IMU, relative_poses


@dataclass
class Cues:
    """What a learned model (or a visual network) tells the filter for the newest interval (``None``: use the fixed
    configuration)."""

    sigma_lat: float | None = None
    sigma_up: float | None = None
    speed: float | None = None
    speed_sigma: float | None = None
    p_stop: float | None = None
    speed_update: bool = True  # False: the speed only initialises the filter
    speed_scaled: bool = False  # True: a sensor with its own scale measured it (the filter estimates the scale)
    source: str = 'learned_speed'  # what measured the speed: its name in the filter's update counts


WINDOW = 10  # intervals
ROWS = 10 * WINDOW
BANDS = ((1, 3), (3, 6), (6, 12), (12, 25), (25, 51))
N_OUT = 5  # speed, log sigma_speed, log sigma_lat, log sigma_up, stop logit


def features(rows: np.ndarray) -> np.ndarray:
    """Feature vector of a causal history ``rows`` (M, 6), newest last (M >= 11; padded at the front to WINDOW)."""
    rows = np.asarray(rows, dtype=np.float64)[:-1]
    have = len(rows)
    if have < ROWS:
        rows = np.concatenate([np.repeat(rows[:1], ROWS - have, axis=0), rows])
    rows = rows[-ROWS:]
    last = rows[-10:]
    spec = np.abs(np.fft.rfft(rows - rows.mean(axis=0), axis=0)) ** 2
    bands = np.log(np.stack([spec[a:b].sum(axis=0) for a, b in BANDS]) + 1e-8).ravel()
    cue = []
    for part in (rows, last):
        ay, wz = part[:, 1].mean(), part[:, 5].mean()
        cue.append(np.clip(ay * wz / (wz * wz + 0.02 ** 2), -40, 40))
    return np.concatenate([last.mean(0), np.log(last.std(0) + 1e-6), rows.mean(0), np.log(rows.std(0) + 1e-6),
                           bands, cue, [min(have, ROWS) / ROWS]])


def sequence_features(imu: np.ndarray) -> np.ndarray:
    """Features (N-1, F) of every frame interval of a sequence, as the engine computes them causally."""
    n_int = (len(imu) - 1) // 10
    out = []
    for k in range(n_int):
        lo = max(0, 10 * (k + 1 - WINDOW))
        out.append(features(imu[lo:10 * (k + 1) + 1]))
    return np.asarray(out)


def sequence_labels(poses: np.ndarray, times: np.ndarray) -> dict[str, np.ndarray]:
    """Per interval: speed (m/s), lateral / vertical velocity in IMU axes (a constant mounting angle removed),
    stopped flag."""
    rel = relative_poses(poses)
    dt = np.diff(times)
    v_imu = (rel[:, :3, 3] @ R_CAM_IMU) / dt[:, None]  # R_CAM_IMU^T t
    speed = np.linalg.norm(v_imu, axis=1)
    moving = speed > 3.0
    # constant camera/IMU mounting angles seen as a lateral / vertical velocity proportional to the speed
    yaw = np.median(v_imu[moving, 1] / v_imu[moving, 0]) if moving.any() else 0.0
    pitch = np.median(v_imu[moving, 2] / v_imu[moving, 0]) if moving.any() else 0.0
    lat = v_imu[:, 1] - yaw * v_imu[:, 0]
    up = v_imu[:, 2] - pitch * v_imu[:, 0]
    return {'speed': speed, 'lat': lat, 'up': up, 'stop': (speed * dt < 0.05).astype(np.float64)}


# --------------------------------------------------------------------------------------------------- model
def _build(n_in: int, hidden: int):
    import torch

    return torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, hidden),
                               torch.nn.Tanh(), torch.nn.Linear(hidden, N_OUT))


def _loss(out, y):
    import torch

    speed = torch.nn.functional.softplus(out[:, 0])
    ls, ll, lu = out[:, 1].clamp(-5, 3), out[:, 2].clamp(-7, 2), out[:, 3].clamp(-7, 2)
    nll_s = 0.5 * ((y[:, 0] - speed) / ls.exp()) ** 2 + ls
    nll_l = 0.5 * (y[:, 1] / ll.exp()) ** 2 + ll
    nll_u = 0.5 * (y[:, 2] / lu.exp()) ** 2 + lu
    bce = torch.nn.functional.binary_cross_entropy_with_logits(out[:, 4], y[:, 3])
    parts = torch.stack([nll_s.mean(), nll_l.mean(), nll_u.mean(), bce])
    return parts.sum(), parts


def _stack(datasets):
    x = np.concatenate([d[0] for d in datasets])
    lab = [d[1] for d in datasets]
    y = np.concatenate([np.stack([lb['speed'], lb['lat'], lb['up'], lb['stop']], 1) for lb in lab])
    return x, y


def train(train_data: list[tuple[np.ndarray, dict]], val_data: list[tuple[np.ndarray, dict]], work: str | Path,
          epochs: int = 300, hidden: int = 64, lr: float = 3e-3, batch: int = 512, seed: int = 0,
          save_every: int = 25, log=print) -> dict:
    """Train :class:`CueNet` on ``(features, labels)`` pairs; resumable in ``work``; returns the best weights."""
    import torch

    torch.set_num_threads(1)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    x, y = _stack(train_data)
    xv, yv = _stack(val_data)
    mean, std = x.mean(0), x.std(0) + 1e-6
    xt = torch.tensor((x - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32)
    xvt = torch.tensor((xv - mean) / std, dtype=torch.float32)
    yvt = torch.tensor(yv, dtype=torch.float32)
    torch.manual_seed(seed)
    net = _build(x.shape[1], hidden)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-5)
    state_path = work / 'state.pt'
    start, best, best_state, history = 0, math.inf, None, []
    if state_path.is_file():
        state = torch.load(state_path, weights_only=False)
        net.load_state_dict(state['net'])
        opt.load_state_dict(state['opt'])
        start, best, best_state, history = state['epoch'], state['best'], state['best_state'], state['history']
        log(f'resumed at epoch {start} (best validation loss {best:.4f})')
    gen = torch.Generator().manual_seed(seed + start)
    started = time.perf_counter()
    for epoch in range(start, epochs):
        net.train()
        perm = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(xt), batch):
            idx = perm[i:i + batch]
            loss, _ = _loss(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            val, parts = _loss(net(xvt), yvt)
        history.append(float(val))
        if float(val) < best:
            best = float(val)
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        if (epoch + 1) % save_every == 0 or epoch + 1 == epochs:
            torch.save({'net': net.state_dict(), 'opt': opt.state_dict(), 'epoch': epoch + 1, 'best': best,
                        'best_state': best_state, 'history': history}, state_path)
            log(f'epoch {epoch + 1}: val {float(val):.4f} (speed {parts[0]:.3f} lat {parts[1]:.3f} '
                f'up {parts[2]:.3f} stop {parts[3]:.4f}) best {best:.4f} [{time.perf_counter() - started:.0f} s]')
    weights = {k: v.numpy().astype(np.float64).tolist() for k, v in best_state.items()}
    return {'mean': mean.tolist(), 'std': std.tolist(), 'weights': weights, 'hidden': hidden,
            'best_val_loss': best, 'epochs': epochs}


def train_stop(train_data: list[tuple[np.ndarray, dict]], l2: float = 1e-2) -> dict:
    """Class-balanced logistic regression of the stop flag on the standardised features (L-BFGS).

    Stops are rare (45 frames in 00 and 08, none in the other training sequences), so a linear model with a
    class weight; the engine only applies its zero-velocity update while the filter's own speed is low too."""
    import torch

    torch.set_num_threads(1)
    x = np.concatenate([d[0] for d in train_data])
    y = np.concatenate([d[1]['stop'] for d in train_data])
    mean, std = x.mean(0), x.std(0) + 1e-6
    X = torch.tensor((x - mean) / std, dtype=torch.float64)
    Y = torch.tensor(y, dtype=torch.float64)
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    pos_weight = (len(Y) - Y.sum()) / Y.sum().clamp(min=1)
    opt = torch.optim.LBFGS([w, b], max_iter=300)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(X @ w + b, Y, pos_weight=pos_weight)
        loss = loss + l2 * (w ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return {'mean': mean.tolist(), 'std': std.tolist(), 'w': w.detach().numpy().tolist(),
            'b': float(b.detach()[0]), 'l2': l2, 'positives': int(y.sum())}


class LearnedCues:
    """Numpy inference of a trained :class:`CueNet`; ``scales`` multiply the predicted sigmas (tuned on the
    training sequences) and ``use`` picks which cues reach the filter (``'noise'``, ``'speed'``, ``'stop'``)."""

    def __init__(self, params: dict, use: tuple[str, ...] = ('noise', 'speed', 'stop'),
                 scales: dict[str, float] | None = None, stop_threshold: float = 0.5,
                 speed_updates: bool = True) -> None:
        self.params = params
        self.mean = np.asarray(params['mean'])
        self.std = np.asarray(params['std'])
        w = params['weights']
        self.layers = [(np.asarray(w[f'{i}.weight']), np.asarray(w[f'{i}.bias'])) for i in (0, 2, 4)]
        self.use = tuple(use)
        self.scales = {'lat': 1.0, 'up': 1.0, 'speed': 1.0, **(scales or {})}
        self.stop_threshold = float(self.scales.get('stop_threshold', stop_threshold))
        lr = params.get('stop_lr')
        self.stop_lr = None if lr is None else (np.asarray(lr['mean']), np.asarray(lr['std']), np.asarray(lr['w']),
                                                float(lr['b']))
        self.speed_updates = speed_updates

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> 'LearnedCues':
        return cls(json.loads(Path(path).read_text()), **kwargs)

    def forward(self, feats: np.ndarray) -> np.ndarray:
        """Raw outputs (M, 5); the stop logit comes from the logistic regression when the parameters have one."""
        feats = np.atleast_2d(feats)
        h = (feats - self.mean) / self.std
        for i, (W, b) in enumerate(self.layers):
            h = h @ W.T + b
            if i < 2:
                h = np.tanh(h)
        if self.stop_lr is not None:
            mean, std, w, b = self.stop_lr
            h[:, 4] = ((feats - mean) / std) @ w + b
        return h

    def cues_from_output(self, o: np.ndarray) -> Cues:
        cues = Cues()
        if 'noise' in self.use:  # sigma = scale * predicted^gamma; a scale <= 0 leaves that axis to the config
            gamma = self.scales.get('gamma', 1.0)
            if self.scales['lat'] > 0:
                cues.sigma_lat = float(np.exp(gamma * np.clip(o[2], -7, 2)) * self.scales['lat'])
            if self.scales['up'] > 0:
                cues.sigma_up = float(np.exp(gamma * np.clip(o[3], -7, 2)) * self.scales['up'])
        if 'speed' in self.use or 'speed_init' in self.use:
            cues.speed = float(np.logaddexp(0.0, o[0]))
            cues.speed_sigma = float(np.exp(np.clip(o[1], -5, 3)) * self.scales['speed'])
            cues.speed_update = 'speed' in self.use
        if 'stop' in self.use:
            p = 1.0 / (1.0 + np.exp(-o[4]))
            cues.p_stop = float(p > self.stop_threshold)
        return cues

    def predict(self, rows: np.ndarray, dt: float) -> Cues:
        return self.cues_from_output(self.forward(features(rows))[0])


class PrecomputedCues:
    """Cues of a whole sequence computed in one batch (the same numbers as streaming, faster for studies)."""

    def __init__(self, learned: LearnedCues, feats: np.ndarray) -> None:
        self.learned = learned
        self.outputs = learned.forward(feats)
        self.k = 0

    def predict(self, rows: np.ndarray, dt: float) -> Cues:
        cues = self.learned.cues_from_output(self.outputs[self.k])
        self.k += 1
        return cues


__all__ = ['Cues', 'LearnedCues', 'PrecomputedCues', 'features', 'sequence_features', 'sequence_labels', 'train',
           'train_stop']


VARIANTS = {
    'fixed_v0': (),  # fixed constraint noise, starts at speed 0 (no learning at all)
    'fixed': ('speed_init',),  # fixed noise, initial speed from the learned cue
    'noise': ('speed_init', 'noise'),  # learned constraint noise
    'noise_stop': ('speed_init', 'noise', 'stop'),  # + learned stop detector (ZUPT)
    'fixed_stop': ('speed_init', 'stop'),  # fixed noise + learned stop detector
    'speed': ('speed', 'noise', 'stop'),  # + the learned speed as a measurement every frame
}


# cue scales chosen on the training sequences 00 01 02 08 09 (mean t_rel): learned lateral sigma = 2 sqrt(predicted)
# with the vertical one left to the config; stop threshold 0.99 (with zupt_max_speed 0.5); speed sigma x 2 (gated)
VARIANT_SCALES = {
    'noise': {'lat': 2.0, 'up': 0.0, 'gamma': 0.5},
    'noise_stop': {'lat': 2.0, 'up': 0.0, 'gamma': 0.5, 'stop_threshold': 0.99},
    'fixed_stop': {'stop_threshold': 0.99},
    'speed': {'lat': 2.0, 'up': 0.0, 'gamma': 0.5, 'stop_threshold': 0.99, 'speed': 2.0},
}


def make_cues(variant: str, params: dict | None, feats: np.ndarray | None, scales: dict | None = None):
    """The cue provider of a variant (``None`` for ``fixed_v0``); ``feats`` precomputed -> batch inference.
    ``scales`` override the variant's :data:`VARIANT_SCALES`."""
    use = VARIANTS[variant]
    if not use:
        return None
    if params is None:
        raise ValueError(f'variant {variant} needs learned cue parameters')
    learned = LearnedCues(params, use=use, scales={**VARIANT_SCALES.get(variant, {}), **(scales or {})})
    return PrecomputedCues(learned, feats) if feats is not None else learned
