"""Bus messages ↔ MCAP records: JSON messages with JSON schemas, camera frames as Foxglove images.

Each topic is one MCAP channel (topic = its key expression, metadata ``topic`` =
its name in shared/topics.py) with message encoding ``json``. Its schema is the
msgspec struct's own JSON schema (``msgspec.json.schema`` of a field-named copy:
the wire form is a compact array, which no viewer could label). Frames are
``raw`` (foxglove.RawImage, mono8; the MCAP chunks are zstd-compressed) or
``png`` (foxglove.CompressedImage), both lossless, so that perception run on a
replayed recording sees the very pixels it saw live; or ``jpeg``
(foxglove.CompressedImage), lossy but a tenth of raw's bytes at
``JPEG_QUALITY``, for long recordings (`just up record=1`). Raw is
`softstewart record`'s default because a 1280x720 PNG costs several times more
to encode and decode than zstd does for the same bytes.
"""

from __future__ import annotations

import base64
import json
from functools import cache

import msgspec

from shared import schemas as s
from shared.topics import topic

ENCODING = "json"
FRAME_FORMATS = ("raw", "png", "jpeg")
JPEG_QUALITY = 80  # above it the bytes double and perception's estimates come no closer to the raw frames'
                   # (the sensor noise, not the compression, is what moves them)

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
# Foxglove's image schemas, as their public JSON schemas describe them
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format: jpeg, png, webp or avif"},
    },
}
RAW_IMAGE_SCHEMA = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "width": {"type": "integer", "minimum": 0, "description": "Image width"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height"},
        "encoding": {"type": "string", "description": "Encoding of the raw image data"},
        "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
    },
}


@cache
def named(tp: type[s.Msg]) -> type[msgspec.Struct]:
    """A copy of message type ``tp`` encoded as an object with field names (the JSON/MCAP form)."""
    fields = [(f.name, f.type, f.default) for f in msgspec.structs.fields(tp)]
    return msgspec.defstruct(tp.__name__, fields, kw_only=True)


def schema(name: str, frame_format: str = "raw") -> tuple[str, bytes]:
    """(schema name, JSON schema) of topic ``name``'s channel."""
    tp = topic(name).type
    if tp is s.Frame:
        sc = RAW_IMAGE_SCHEMA if _check_format(frame_format) == "raw" else COMPRESSED_IMAGE_SCHEMA
        return sc["title"], json.dumps(sc).encode()
    doc = msgspec.json.schema(named(tp))
    body = dict(doc["$defs"][tp.__name__]) if "$defs" in doc else doc
    body["title"] = f"softstewart.{tp.__name__}"
    body["description"] = (tp.__doc__ or "").strip().splitlines()[0]
    return body["title"], json.dumps(body).encode()


def _check_format(frame_format: str) -> str:
    if frame_format not in FRAME_FORMATS:
        raise ValueError(f"frame format must be one of {', '.join(FRAME_FORMATS)}, got {frame_format!r}")
    return frame_format


def encode(name: str, msg: s.Msg, frame_format: str = "raw") -> bytes:
    """The JSON record of ``msg`` on topic ``name`` (a frame becomes a Foxglove image)."""
    if isinstance(msg, s.Frame):
        if len(msg.data) != msg.width * msg.height:
            raise ValueError(f"frame of {len(msg.data)} bytes is not {msg.width}x{msg.height}")
        t = msg.capture_stamp_ns
        head = {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": "camera"}
        if _check_format(frame_format) == "raw":
            head.update(width=msg.width, height=msg.height, encoding="mono8", step=msg.width)
            # base64 needs no JSON escaping: splice it in rather than have json.dumps scan a megabyte
            return json.dumps(head).encode()[:-1] + b', "data": "' + base64.b64encode(msg.data) + b'"}'
        import cv2
        import numpy as np

        img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
        if frame_format == "png":
            # zlib level 1, Huffman coding only: the cheapest lossless PNG, the smallest for the sim's noisy frames
            ok, enc = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1,
                                                 cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY])
        else:
            ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise ValueError(f"{frame_format} encoding failed")
        head["format"] = frame_format
        return json.dumps(head).encode()[:-1] + b', "data": "' + base64.b64encode(enc.tobytes()) + b'"}'
    tp = named(type(msg))
    return msgspec.json.encode(tp(**{f: getattr(msg, f) for f in msg.__struct_fields__}))


def decode(name: str, data: bytes) -> s.Msg:
    """The message of topic ``name`` from its JSON record (checked against the message type)."""
    tp = topic(name).type
    if tp is s.Frame:
        d = msgspec.json.decode(data)
        t = int(d["timestamp"]["sec"]) * 1_000_000_000 + int(d["timestamp"]["nsec"])
        pix = base64.b64decode(d["data"])
        if "format" in d:  # CompressedImage
            import cv2
            import numpy as np

            img = cv2.imdecode(np.frombuffer(pix, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None or img.ndim != 2:
                raise ValueError("frame record is not a grayscale image")
            return s.Frame(capture_stamp_ns=t, width=img.shape[1], height=img.shape[0], data=img.tobytes())
        w, h = int(d["width"]), int(d["height"])
        if d.get("encoding") != "mono8" or int(d.get("step", w)) != w or len(pix) != w * h:
            raise ValueError(f"frame record is not a packed mono8 {w}x{h} image")
        return s.Frame(capture_stamp_ns=t, width=w, height=h, data=pix)
    obj = msgspec.json.decode(data, type=named(tp))
    return tp(**msgspec.structs.asdict(obj))


def shift_stamps(msg: s.Msg, offset_ns: int) -> s.Msg:
    """``msg`` with every absolute time (``*_ns`` fields that are set) moved by ``offset_ns``, seq cleared.

    Differences between stamps are kept exactly, so velocity estimates and latencies are as recorded.
    """
    fields = {"seq": 0}
    for f in msg.__struct_fields__:
        v = getattr(msg, f)
        if f.endswith("_ns") and isinstance(v, int) and v > 0:
            fields[f] = v + offset_ns
    return msgspec.structs.replace(msg, **fields)
