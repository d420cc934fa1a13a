"""What real cameras do to an image that the renderer does not: grey sensors, exposure and gamma, sensor noise,
motion blur, vignetting and JPEG compression.

:class:`CameraEffects` is one camera (its settings fixed for a sequence; the noise drawn anew for every frame);
:meth:`CameraEffects.sample` draws one from the ranges of :data:`RANGES`, which are a priori ranges of automotive
and robot cameras (not fitted to any evaluation frame). :meth:`CameraEffects.apply` turns a rendered ``rgb8`` frame
into what that camera would have delivered, still ``rgb8`` (a grey camera's frame copied to three channels, as the
real-snippet report feeds a colour model a grey camera).
"""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

RANGES = {
    'grey': 0.5,                  # probability of a grey (mono) sensor
    'gain': (0.6, 1.5),           # exposure: intensity factor, log-uniform
    'gamma': (0.7, 1.4),          # tone curve exponent, log-uniform
    'noise': (0.0, 4.0),          # sensor noise std (8-bit levels), uniform
    'blur': (0.0, 3.0),           # motion blur length (pixels, vertical: forward motion smears the road), uniform
    'vignetting': (0.0, 0.4),     # intensity lost at the image corners, uniform
    'jpeg_quality': (60, 100),    # 100: no compression, uniform over integers
}


@dataclasses.dataclass(frozen=True)
class CameraEffects:
    """One camera: ``grey`` sensor, exposure ``gain``, tone curve ``gamma``, sensor ``noise`` std (8-bit levels),
    vertical motion ``blur`` (pixels), ``vignetting`` (fraction lost at the corners) and ``jpeg_quality`` (100: none);
    the defaults change nothing."""

    grey: bool = False
    gain: float = 1.0
    gamma: float = 1.0
    noise: float = 0.0
    blur: float = 0.0
    vignetting: float = 0.0
    jpeg_quality: int = 100

    def __post_init__(self) -> None:
        if not (self.gain > 0 and self.gamma > 0 and self.noise >= 0 and self.blur >= 0
                and 0 <= self.vignetting < 1 and 1 <= self.jpeg_quality <= 100):
            raise ValueError(f'camera effects need gain, gamma > 0, noise, blur >= 0, vignetting in [0, 1) and JPEG '
                             f'quality 1-100; got {self}')

    @classmethod
    def sample(cls, rng: np.random.Generator) -> CameraEffects:
        """A camera drawn from :data:`RANGES`."""
        def log_uniform(low: float, high: float) -> float:
            return float(math.exp(rng.uniform(math.log(low), math.log(high))))

        return cls(grey=bool(rng.random() < RANGES['grey']), gain=log_uniform(*RANGES['gain']),
                   gamma=log_uniform(*RANGES['gamma']), noise=float(rng.uniform(*RANGES['noise'])),
                   blur=float(rng.uniform(*RANGES['blur'])), vignetting=float(rng.uniform(*RANGES['vignetting'])),
                   jpeg_quality=int(rng.integers(RANGES['jpeg_quality'][0], RANGES['jpeg_quality'][1] + 1)))

    def apply(self, image: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """``image`` (H, W, 3) ``rgb8`` as this camera delivers it (``rgb8``); ``rng`` draws the frame's noise (None:
        no noise). ValueError for another shape or type."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f'camera effects take rgb8 frames (H, W, 3) uint8, got {image.shape} {image.dtype}')
        x = image.astype(np.float32) / 255.0
        if self.grey:
            x = np.repeat(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
        if self.blur >= 1.0:
            length = int(round(self.blur))
            x = cv2.filter2D(x, -1, np.full((length, 1), 1.0 / length, np.float32))
        if self.vignetting > 0:
            h, w = x.shape[:2]
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r2 = ((xx - (w - 1) / 2) / (w / 2)) ** 2 + ((yy - (h - 1) / 2) / (h / 2)) ** 2  # 2 at the corners
            x = x * (1.0 - self.vignetting * r2 / 2.0)[..., None]
        x = np.clip(x * self.gain, 0.0, 1.0) ** (1.0 / self.gamma)
        out = x * 255.0
        if self.noise > 0 and rng is not None:  # a grey sensor's noise is one value a pixel, in all three channels
            out = out + rng.normal(0.0, self.noise, (*out.shape[:2], 1) if self.grey else out.shape)
        out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        if self.jpeg_quality < 100:
            ok, data = cv2.imencode('.jpg', cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            out = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return out


__all__ = ['RANGES', 'CameraEffects']
