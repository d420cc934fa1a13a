"""``sensor_msgs/CompressedImage`` payloads as image_transport's ``compressed`` plugin writes and reads them.

``format`` is ``'<encoding>; <jpeg|png> compressed <payload encoding>'`` (compressed_image_transport): colour
images are encoded from BGR (``'rgb8; jpeg compressed bgr8'``), grey ones as they are, with an empty payload
encoding (``'mono8; png compressed '``). Decoding also takes a bare ``'jpeg'`` / ``'jpg'`` / ``'png'``
(cv_bridge's ``toCompressedImageMsg``; the payload is then OpenCV's BGR order) and a payload stored as ``rgb8``.
"""
from __future__ import annotations

import cv2
import numpy as np

CODECS = ('jpeg', 'png')
ENCODINGS = ('mono8', 'rgb8', 'bgr8')  # what encode_image takes
PNG_LEVEL = 3  # zlib level: 3 is within 2 % of level 9's size on KITTI frames, at a third of its time
_SUFFIX = {'jpeg': '.jpg', 'png': '.png'}
_BARE = {'jpeg': 'jpeg', 'jpg': 'jpeg', 'png': 'png'}
_COLOUR = {'rgb8': 'rgb8', 'rgba8': 'rgb8', 'bgr8': 'bgr8', 'bgra8': 'bgr8'}  # source -> 3-channel result


class CompressedImageError(ValueError):
    """An image that cannot be compressed as asked, or a CompressedImage that cannot be decoded."""


def compressed_format(encoding: str, codec: str) -> str:
    """The ``format`` string compressed_image_transport writes for an ``encoding`` image compressed by ``codec``."""
    return f'{encoding}; {codec} compressed ' + ('' if encoding == 'mono8' else 'bgr8')


def encode_image(image: np.ndarray, encoding: str, codec: str, jpeg_quality: int = 95) -> tuple[str, np.ndarray]:
    """``(format, data)`` of a uint8 ``mono8`` (H, W) / ``rgb8`` / ``bgr8`` (H, W, 3) image, encoded with OpenCV."""
    if codec not in CODECS:
        raise CompressedImageError(f'unknown codec {codec!r}; expected one of {", ".join(CODECS)}')
    if encoding not in ENCODINGS:
        raise CompressedImageError(f'cannot compress {encoding!r} images; expected one of {", ".join(ENCODINGS)}')
    if not 0 <= jpeg_quality <= 100:
        raise CompressedImageError(f'JPEG quality must be 0..100, got {jpeg_quality}')
    shape = image.shape[:2] if encoding == 'mono8' else (*image.shape[:2], 3)
    if image.dtype != np.uint8 or image.shape != shape:
        raise CompressedImageError(f'{encoding} image must be uint8 of shape {shape}, got {image.dtype} {image.shape}')
    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if encoding == 'rgb8' else image
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if codec == 'jpeg' else [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL]
    ok, data = cv2.imencode(_SUFFIX[codec], pixels, params)
    if not ok:
        raise CompressedImageError(f'OpenCV could not encode a {image.shape} {encoding} image as {codec}')
    return compressed_format(encoding, codec), data.reshape(-1)


def parse_format(text: str) -> tuple[str | None, str, str | None]:
    """``(source encoding, codec, payload encoding)`` of a CompressedImage ``format``; None where it names none."""
    if ';' not in text:
        codec = _BARE.get(text.strip().lower())
        if codec is None:
            raise CompressedImageError(f'unsupported CompressedImage format {text!r}; expected '
                                       "'<encoding>; jpeg|png compressed [bgr8]' or 'jpeg' / 'png'")
        return None, codec, None
    source, _, rest = text.partition(';')
    words = rest.split()
    if len(words) not in (2, 3) or words[0] not in CODECS or words[1] != 'compressed':
        raise CompressedImageError(f'unsupported CompressedImage format {text!r}; expected '
                                   "'<encoding>; jpeg|png compressed [bgr8]' (compressedDepth is not supported)")
    return source.strip() or None, words[0], words[2] if len(words) == 3 else None


def decode_image(text: str, data: bytes | np.ndarray) -> tuple[np.ndarray, str]:
    """``(image, encoding)`` of a CompressedImage: (H, W) ``mono8``, or (H, W, 3) in the source's channel order
    (``rgb8`` for rgb8 / rgba8 sources, else ``bgr8``; compressed_image_transport drops alpha)."""
    source, codec, payload = parse_format(text)
    buffer = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else \
        np.asarray(data, dtype=np.uint8).reshape(-1)
    image = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED) if buffer.size else None
    if image is None:
        raise CompressedImageError(f'cannot decode {buffer.size} bytes as {codec} (format {text!r})')
    if image.dtype != np.uint8:
        raise CompressedImageError(f'{codec} image of {image.dtype} (format {text!r}); only 8-bit images are read')
    if image.ndim == 2:
        if source in _COLOUR:
            raise CompressedImageError(f'format {text!r} names a colour image but the {codec} data is grey')
        return image, 'mono8'
    if image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    stored = 'rgb8' if payload == 'rgb8' else 'bgr8'
    wanted = _COLOUR.get(source or '', stored)
    return (image if wanted == stored else np.ascontiguousarray(image[:, :, ::-1])), wanted
