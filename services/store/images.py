"""Camera images in the replay: field names, per-camera codecs, encoding on write, decoding on sample.

A transition's images are fields named `obs_images/<camera>` and `next_obs_images/<camera>`
(the observation's `images` map flattened like `obs_state`), each uint8 [H, W, 3] RGB. The
replay stores every such field compressed with its camera's `ImageCodec`:
- `zstd` (the default): lossless, the raw RGB bytes compressed with Zstandard at level 3. On
  rendered ManiSkill scenes it stores as few bytes as PNG at 64x64 and fewer at 224x224, and
  decodes 6x faster than JPEG and more than 10x faster than PNG (docs/RESULTS.md, Replay): a
  sampler of image transitions is bound by decoding, so this is the learner's codec;
- `png`: lossless, zlib level 1 (decoding costs the same at any level; level 1 encodes several
  times faster than the default 6 for ~15 % more bytes), for files any image tool opens;
- `jpeg` at a `quality` from 1 to 100: lossy, 4:4:4 chroma (no subsampling, which costs small
  images their colour edges). At quality 90 the tests hold smooth rendered scenes to a PSNR of
  at least 35 dB; lower qualities give fewer bytes and more error.
The files are standard Zstandard frames (the image's shape is in the schema) or PNG / JPEG (RGB)
files, readable by any image library. Codec and quality are
part of the buffer's schema, so every writer of a buffer encodes a camera the same way and a
reader learns how to decode from Redis. Decoding never runs anything a stored value names: the
format is the one of the schema, checked against the file's signature.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.store.serialize import SerializationError
from structrl.transitions import NEXT_OBS_IMAGES, OBS_IMAGES
from structrl.vla_fields import CAMERA_NAME

IMAGE_FIELD = re.compile(f"(?:{re.escape(OBS_IMAGES)}|{re.escape(NEXT_OBS_IMAGES)})(?P<camera>{CAMERA_NAME.pattern})")
_SIGNATURES = {"zstd": b"\x28\xb5\x2f\xfd", "png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
PNG_LEVEL = 1
MAX_FRAMES_BYTES = 1 << 30  # one frames array of a rollout segment: 1 GiB is ~7,000 frames at 224 px
ZSTD_LEVEL = 3  # levels 1-9 decode at the same speed; 3 encodes fast and within 3 % of 9's bytes
_zstd = threading.local()  # a Zstandard (de)compressor is not thread safe: one per thread


def _zstd_codec(kind: str):
    import zstandard

    if not hasattr(_zstd, kind):
        make = (lambda: zstandard.ZstdCompressor(level=ZSTD_LEVEL)) if kind == "c" else zstandard.ZstdDecompressor
        setattr(_zstd, kind, make())
    return getattr(_zstd, kind)


def image_camera(field: str) -> str | None:
    """The camera of an image field name (`obs_images/wrist` -> `wrist`), None for any other field."""
    m = IMAGE_FIELD.fullmatch(field)
    return m.group("camera") if m else None


@dataclass(frozen=True)
class ImageCodec:
    """How one camera's images are stored: `zstd` or `png` (lossless), or `jpeg` at `quality` (lossy)."""

    format: Literal["zstd", "png", "jpeg"] = "zstd"
    quality: int = 90  # jpeg only: 1 (smallest, most error) to 100

    def __post_init__(self) -> None:
        if self.format not in _SIGNATURES:
            raise ValueError(f"image codec must be one of {list(_SIGNATURES)}, got {self.format!r}")
        if not 1 <= self.quality <= 100:
            raise ValueError(f"jpeg quality must lie in [1, 100], got {self.quality}")

    @property
    def lossless(self) -> bool:
        return self.format != "jpeg"

    def describe(self) -> list:
        """The schema's text for this codec: ["zstd"], ["png"] or ["jpeg", quality]."""
        return [self.format] if self.lossless else ["jpeg", self.quality]

    @classmethod
    def parse(cls, text: Sequence) -> ImageCodec:
        text = list(text)
        if text in (["zstd"], ["png"]):
            return cls(text[0])
        if len(text) == 2 and text[0] == "jpeg":
            return cls("jpeg", int(text[1]))
        raise ValueError(f"{text!r} is not an image codec (['zstd'], ['png'] or ['jpeg', quality])")

    def encode(self, image: np.ndarray) -> bytes:
        """One uint8 [H, W, 3] RGB image as a Zstandard frame, PNG or JPEG bytes."""
        if self.format == "zstd":
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
                raise SerializationError(f"an image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
            return _zstd_codec("c").compress(np.ascontiguousarray(image).data)
        import cv2  # only buffers with PNG or JPEG cameras need OpenCV

        bgr = np.ascontiguousarray(image[..., ::-1])  # OpenCV writes BGR; the file holds RGB
        if self.lossless:
            params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL]
        else:
            params = [cv2.IMWRITE_JPEG_QUALITY, self.quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                      cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]  # fmt: skip
        ok, buf = cv2.imencode(".png" if self.lossless else ".jpg", bgr, params)
        if not ok:
            raise SerializationError(f"{self.format} encoding of a {list(image.shape)} image failed")
        return buf.tobytes()

    def decode(self, data: bytes | memoryview, shape: tuple[int, ...], name: str) -> np.ndarray:
        """The uint8 [H, W, 3] RGB image of `data` (read-only for zstd); SerializationError naming
        `name` unless it is this codec's format at `shape`. A Zstandard frame must declare exactly
        the image's size before anything is decompressed, so a corrupt or hostile value cannot make
        the sampler allocate more than one image."""
        if bytes(data[: len(_SIGNATURES[self.format])]) != _SIGNATURES[self.format]:
            raise SerializationError(f"field {name!r}: stored bytes are not a {self.format} image")
        if self.format == "zstd":
            import zstandard

            size = int(np.prod(shape))
            try:
                declared = zstandard.frame_content_size(data)
                if declared < 0:
                    raise SerializationError(f"field {name!r}: stored zstd image declares no size (corrupt?)")
                if declared != size:
                    raise SerializationError(f"field {name!r}: stored image of {declared} bytes is not "
                                             f"{list(shape)} ({size} bytes; corrupt?)")  # fmt: skip
                raw = _zstd_codec("d").decompress(data, max_output_size=size)
            except zstandard.ZstdError as e:
                raise SerializationError(f"field {name!r}: stored zstd image is corrupt ({e})") from None
            if len(raw) != size:
                raise SerializationError(f"field {name!r}: decoded {len(raw)} bytes, not {list(shape)} (corrupt?)")
            return np.frombuffer(raw, np.uint8).reshape(shape)
        import cv2

        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
        if image is None or image.shape != tuple(shape):
            got = None if image is None else list(image.shape)
            raise SerializationError(f"field {name!r}: decoded image {got} is not {list(shape)} (corrupt?)")
        return image


def encode_frames(codec: ImageCodec, frames: np.ndarray) -> bytes:
    """A stack of uint8 frames [K, H, W, 3] (K >= 1) as one image file of K*H rows: the rollout
    queue's form of a segment's frames (one file per camera, so the codec's fixed cost is paid
    once per segment). Lossless codecs only give back exactly these frames."""
    k, h, w, _ = frames.shape
    return codec.encode(np.ascontiguousarray(frames).reshape(k * h, w, 3))


def decode_frames(codec: ImageCodec, data: bytes | memoryview, shape: tuple[int, ...], name: str) -> np.ndarray:
    """The frames [K, H, W, 3] of `encode_frames`; SerializationError naming `name` on a mismatch.
    The shape comes with the message, so frames past `MAX_FRAMES_BYTES` are refused before any
    decoding (a small file must not make the reader allocate what its message claims)."""
    if len(shape) != 4 or shape[-1] != 3 or min(shape) < 1:
        raise SerializationError(f"field {name!r}: frames of shape {list(shape)} are not [K>=1, H, W, 3]")
    if int(np.prod(shape, dtype=np.int64)) > MAX_FRAMES_BYTES:
        raise SerializationError(f"field {name!r}: frames of shape {list(shape)} are over {MAX_FRAMES_BYTES} bytes")
    k, h, w, _ = shape
    frames = codec.decode(data, (k * h, w, 3), name).reshape(shape)
    return frames if frames.flags.writeable else frames.copy()


class ImageCoder:
    """Encodes and decodes the image fields of a schema, on `threads` threads (Zstandard and OpenCV
    release the GIL while they work, so a sampler decoding a minibatch on two threads takes about half as long).

    One stored value per transition holds all its images. The images of a transition that share a
    codec and a shape (two cameras, observation and next observation) are stacked vertically into
    one file: a JPEG decoder's fixed cost is then paid once per transition instead of once per
    image (a quarter less time and a third fewer bytes for four 64x64 frames). JPEG images are
    stacked only when their height is a multiple of 8, so no 8x8 block spans two of them and each
    decodes to exactly the pixels it would decode to alone. The value is a little-endian uint32
    length per file (groups in name order), then the files. A sampler decodes each stored value
    once, however often a minibatch drew it.
    """

    def __init__(self, fields: Mapping[str, tuple[tuple[int, ...], ImageCodec]], *, threads: int = 1) -> None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.names = tuple(sorted(fields))
        self.fields = dict(fields)
        self.threads = threads
        groups: dict[tuple, list[str]] = {}
        for name in self.names:
            shape, codec = self.fields[name]
            stackable = codec.lossless or shape[0] % 8 == 0
            groups.setdefault((shape, codec) if stackable else (shape, codec, name), []).append(name)
        # (codec, shape of one image, the fields stacked in its file, in order)
        self.groups = [(key[1], key[0], tuple(names)) for key, names in groups.items()]
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="replay-images") if threads > 1 else None

    def _map(self, fn, items: list) -> list:
        if self._pool is None or len(items) < 2:
            return [fn(x) for x in items]
        # a few large tasks rather than one per image: each task hand-off costs a lock round trip
        step = -(-len(items) // self.threads)
        parts = [items[i : i + step] for i in range(0, len(items), step)]
        done = self._pool.map(lambda part: [fn(x) for x in part], parts)
        return [y for part in done for y in part]

    def encode_rows(self, arrays: Mapping[str, np.ndarray], rows: Sequence[int]) -> list[bytes]:
        """One stored value per row in `rows`: the images of that transition, encoded."""

        def encode(row: int) -> bytes:
            files = [codec.encode(arrays[names[0]][row] if len(names) == 1
                                  else np.concatenate([arrays[n][row] for n in names], axis=0))
                     for codec, _, names in self.groups]  # fmt: skip
            header = np.asarray([len(f) for f in files], dtype="<u4").tobytes()
            return b"".join([header, *files])

        return self._map(encode, list(rows))

    def decode_values(self, values: Sequence[bytes]) -> dict[str, np.ndarray]:
        """Stacked [n, H, W, 3] arrays per image field of `n` stored values."""
        k = len(self.groups)
        out = {name: np.empty((len(values), *self.fields[name][0]), np.uint8) for name in self.names}

        def decode(i: int) -> None:
            view = memoryview(values[i])
            if len(view) < 4 * k:
                raise SerializationError(f"stored images of {len(view)} bytes have no header of {k} lengths")
            lengths = np.frombuffer(view[: 4 * k], "<u4").tolist()
            if 4 * k + sum(lengths) != len(view):
                raise SerializationError("stored images do not match their length header (truncated or corrupt?)")
            offset = 4 * k
            for (codec, shape, names), length in zip(self.groups, lengths, strict=True):
                h = shape[0]
                image = codec.decode(view[offset : offset + length], (h * len(names), *shape[1:]), names[0])
                for j, name in enumerate(names):
                    out[name][i] = image[j * h : (j + 1) * h]
                offset += length

        self._map(decode, list(range(len(values))))
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
