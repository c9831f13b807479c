"""The scene channels built from a recording afterwards (`coop export-scene`), and read back.

`export_scene` copies a recording's coop channels as they are (schemas, channels and messages, byte for byte;
scene channels already in it are dropped) and adds the scene that `SceneStream` builds from its messages, in
file order, exactly as the live ego does while it records; with `scene_only`, the output holds the scene
alone (to open beside the original in a viewer).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ego.scene.build import SceneSettings, SceneStream, is_scene_topic
from shared import keys
from shared.errors import CoopError
from shared.recording import read_records
from shared.wire import FORECAST_BATCH


@dataclass(frozen=True)
class ExportSummary:
    site: str
    ego: str
    copied: int  # messages of the input copied to the output
    scene: int  # scene messages written
    truncated: bool  # the input ended in a torn chunk (a crash): everything before it was used


def egos_in(path: Path) -> list[tuple[str, str]]:
    """(site, ego) of every ego whose ForecastBatches the recording holds, sorted."""
    found = set()
    for rec in read_records(path, recover=True):
        k = keys.parse(rec.topic)
        if k is not None and k.publisher == "ego" and k.leaf == FORECAST_BATCH.leaf:
            found.add((k.site, k.name))
    return sorted(found)


def choose_ego(path: Path, site: str | None, ego: str | None) -> tuple[str, str]:
    """The (site, ego) to draw: the one given, else the only one in the file; CoopError otherwise."""
    found = egos_in(path)
    if site is not None and ego is not None:
        return site, ego
    matching = [(s, e) for s, e in found if (site is None or s == site) and (ego is None or e == ego)]
    if len(matching) == 1:
        return matching[0]
    if not matching:
        raise CoopError(f"{path}: no ForecastBatch of an ego{'' if ego is None else ' ' + ego} in it: nothing to draw")
    raise CoopError(f"{path}: forecasts of several egos {matching}: say which with --site and --ego")


def _records_raw(path: Path) -> Iterator[Schema | Channel | Message]:
    """Schema, Channel and Message records of an MCAP file in order; a torn tail ends the iteration
    (raises `_Torn` at the end so the caller can say so)."""
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Schema | Channel | Message):
                    yield rec
        except Exception as exc:  # a torn tail after a crash, as read_records(recover=True) takes it
            raise _Torn() from exc


class _Torn(Exception):
    pass


def export_scene(src: Path, dst: Path, settings: SceneSettings, site: str | None = None, ego: str | None = None,
                 scene_only: bool = False) -> ExportSummary:
    """Write `dst`: `src`'s coop channels (unless `scene_only`) and the scene built from them; see the module.
    CoopError if `src` cannot be read or holds no ego's forecasts."""
    if src.resolve() == dst.resolve():
        raise CoopError(f"{dst}: the output must not be the input")
    try:
        site, ego = choose_ego(src, site, ego)
    except OSError as exc:
        raise CoopError(f"{src}: cannot read ({exc.strerror})") from None
    stream = SceneStream(site, ego, settings)
    copied = written = 0
    truncated = False
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="coop export-scene")
        schemas_in: dict[int, Schema] = {}
        channels_in: dict[int, Channel] = {}
        schema_out: dict[int, int] = {}
        channel_out: dict[int, int] = {}
        scene_schema: dict[str, int] = {}
        scene_channel: dict[str, int] = {}
        seq = 0
        try:
            for rec in _records_raw(src):
                if isinstance(rec, Schema):
                    schemas_in[rec.id] = rec
                    continue
                if isinstance(rec, Channel):
                    channels_in[rec.id] = rec
                    continue
                ch = channels_in[rec.channel_id]
                if is_scene_topic(ch.topic):
                    continue
                if not scene_only:
                    if rec.channel_id not in channel_out:
                        sid = 0
                        s = schemas_in.get(ch.schema_id)
                        if s is not None:
                            if s.id not in schema_out:
                                schema_out[s.id] = w.register_schema(s.name, s.encoding, s.data)
                            sid = schema_out[s.id]
                        channel_out[rec.channel_id] = w.register_channel(ch.topic, ch.message_encoding, sid,
                                                                         dict(ch.metadata))
                    w.add_message(channel_out[rec.channel_id], rec.log_time, rec.data, rec.publish_time, seq)
                    seq += 1
                    copied += 1
                for m in stream.feed(ch.topic, rec.data, rec.log_time):
                    if m.topic not in scene_channel:
                        if m.schema.name not in scene_schema:
                            scene_schema[m.schema.name] = w.register_schema(m.schema.name, "jsonschema", m.schema.schema)
                        scene_channel[m.topic] = w.register_channel(m.topic, "json", scene_schema[m.schema.name])
                    w.add_message(scene_channel[m.topic], m.log_time_ns, m.data, m.log_time_ns, seq)
                    seq += 1
                    written += 1
        except _Torn:
            truncated = True
        w.finish()
    return ExportSummary(site, ego, copied, written, truncated)
