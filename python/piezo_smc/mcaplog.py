"""Read the MCAP logs written by ``piezo-rt`` (format: docs/mcap-log.md).

``load(path)`` returns one numpy array per field of the full-rate
``/piezo/batch`` channel (``t_s``, ``position_m``, ``command_v``, ...), plus
``events`` and ``meta`` (lists of dicts, as object arrays). A file cut short
by a crash (SIGKILL) loads up to its last complete chunk. The record layout comes
from the channel's ``fields`` metadata, so older logs load too: those written
before ``rig_seq`` (the rig's seq per sample, its period counter where
``meta[0]["rig_seq_counts_periods"]``) have no ``rig_seq`` array.

``recover(src, dst)`` (``piezo log recover RUN.mcap --out FIXED.mcap``)
copies every complete message of a damaged or truncated MCAP file into a new,
complete one, with a summary.
"""

from __future__ import annotations

import json
import struct

import numpy as np

BATCH_TOPIC = "/piezo/batch"
HEADER_LEN = 16
_TYPES = {"f64": "<f8", "f32": "<f4", "u32": "<u4", "u16": "<u2", "u8": "u1"}


def _dtype(fields: str, record_len: int) -> np.dtype:
    names, formats, offsets = [], [], []
    for item in fields.split(","):
        name, ty, off = item.split(":")
        names.append(name)
        formats.append(_TYPES[ty])
        offsets.append(int(off))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": record_len})


def _messages(f):
    """(channel, message) pairs from a possibly truncated file."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels = {}
    try:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message) and rec.channel_id in channels:
                yield channels[rec.channel_id], rec
    except (McapError, EOFError, struct.error, ValueError):
        return  # truncated: keep what was complete


def load(path) -> dict[str, np.ndarray]:
    """Load a piezo-rt log: per-sample arrays, plus ``events`` and ``meta``."""
    chunks = []
    dtype = None
    events, meta, samples_json = [], [], []
    with open(path, "rb") as f:
        for ch, msg in _messages(f):
            if ch.topic == BATCH_TOPIC:
                if dtype is None:
                    dtype = _dtype(ch.metadata["fields"], int(ch.metadata["record_len"]))
                count, rec_len = struct.unpack_from("<II", msg.data, 8)
                body = msg.data[HEADER_LEN : HEADER_LEN + count * rec_len]
                chunks.append(np.frombuffer(body, dtype=dtype, count=count))
            elif ch.topic == "/piezo/events":
                events.append(json.loads(msg.data))
            elif ch.topic == "/piezo/meta":
                meta.append(json.loads(msg.data))
            elif ch.topic == "/piezo/sample":
                samples_json.append(msg.data)
    out: dict[str, np.ndarray] = {}
    if dtype is not None and chunks:
        rec = np.concatenate(chunks)
        for name in dtype.names:
            out[name] = np.ascontiguousarray(rec[name])
    out["events"] = np.array(events, dtype=object)
    out["meta"] = np.array(meta, dtype=object)
    out["json_samples"] = np.array([len(samples_json)])
    return out


def recover(src, dst) -> dict:
    """Copy every complete message of ``src`` (an MCAP file cut short or damaged,
    e.g. by a kill during a write) into a new, complete MCAP file ``dst``.

    Returns ``{"messages": n, "complete": bool}``: ``complete`` is False when
    reading ``src`` stopped at a damaged or truncated record. Raises
    ``ValueError`` if ``src`` is not an MCAP file at all.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Header, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    schemas, channels, ids = {}, {}, {}
    n, complete, header = 0, True, None
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = None
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    if w is None:
                        w = Writer(out, compression=CompressionType.ZSTD)
                        w.start(profile=header.profile if header else "", library=header.library if header else "")
                    if rec.channel_id not in ids:
                        ch = channels[rec.channel_id]
                        sid = 0
                        if ch.schema_id in schemas:
                            sc = schemas[ch.schema_id]
                            sid = w.register_schema(sc.name, sc.encoding, sc.data)
                        ids[rec.channel_id] = w.register_channel(ch.topic, ch.message_encoding, sid, ch.metadata)
                    w.add_message(ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    n += 1
        except (McapError, EOFError, struct.error, ValueError) as e:
            if header is None:
                raise ValueError(f"{src}: not an MCAP file ({e})") from e
            complete = False
        if header is None:
            raise ValueError(f"{src}: not an MCAP file")
        if w is None:
            w = Writer(out, compression=CompressionType.ZSTD)
            w.start(profile=header.profile, library=header.library)
        w.finish()
    return {"messages": n, "complete": complete}
