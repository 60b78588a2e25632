"""``silica bag``: read a recording (rosbag2 sqlite3 or MCAP, or ROS 1), pair colour and depth by stamp,
compute each pair, and write a rosbag2 MCAP with the ``/silica/*`` topics and the inputs copied through.

Two passes over the input: the first reads the stamps and pairs the frames, the second copies messages
and computes each pair as soon as both halves have been read (memory stays a few frames, whatever the length).
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from silica_protocol.errors import InputError, SilicaError
from silica_protocol.ros import messages as m
from silica_protocol.ros.frames import OUTPUT_TYPES, OUTPUTS, output_messages, read_frame
from silica_protocol.ros.pairing import nearest, pair_by_stamp

DEFAULT_SLOP_S = 0.05
COPY_MODES = ("inputs", "all", "none")
#: copied with the inputs (``--copy inputs``): the frame tree RViz and Foxglove need
TRANSFORM_TOPICS = ("/tf", "/tf_static")
#: the rosbag2 metadata each distro's ``ros2 bag`` reads; Jazzy and Kilted also read Humble's (version 5), Humble
#: none newer (its parser expects the QoS profiles as a string: rosbag2 #1895, rqt_bag #146)
ROS_DISTROS = {"humble": 5, "jazzy": 9, "kilted": 9}
DEFAULT_ROS_DISTRO = "humble"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"


@dataclass
class BagOptions:
    """What to read and write; ``depth_encoding`` None keeps the input's."""

    color: str
    depth: str
    info: str
    slop_s: float = DEFAULT_SLOP_S
    outputs: tuple = OUTPUTS
    depth_encoding: Optional[str] = None
    copy: str = "inputs"
    prefix: str = "/silica"
    rectified: bool = False
    point_stride: int = 1
    point_color: str = "none"
    progress: bool = True
    ros_distro: str = DEFAULT_ROS_DISTRO


@dataclass
class Summary:
    """Counts of one run; ``skipped`` / ``failed`` / ``alignment_refused`` map a reason to a frame count."""

    color_frames: int = 0
    depth_frames: int = 0
    info_messages: int = 0
    paired: int = 0
    processed: int = 0
    unused_depth: int = 0
    skipped: Counter = field(default_factory=Counter)
    failed: Counter = field(default_factory=Counter)
    alignment_refused: Counter = field(default_factory=Counter)
    written: Counter = field(default_factory=Counter)
    copied: Counter = field(default_factory=Counter)
    not_copied: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {k: dict(v) if isinstance(v, dict) else v for k, v in self.__dict__.items()}

    def lines(self) -> list[str]:
        out = [f"{self.color_frames} colour frames, {self.depth_frames} depth frames, {self.info_messages} camera "
               f"infos: {self.paired} paired, {sum(self.skipped.values())} skipped, {self.processed} processed, "
               f"{sum(self.failed.values())} failed"]
        out += [f"  skipped {n}: {r}" for r, n in self.skipped.most_common()]
        out += [f"  failed {n}: {r}" for r, n in self.failed.most_common()]
        out += [f"  alignment refused {n} (glass pixels left invalid): {r}" for r, n in
                self.alignment_refused.most_common()]
        if self.unused_depth:
            out.append(f"  depth frames left unpaired: {self.unused_depth}")
        out += [f"  not copied: {t}: {r}" for t, r in self.not_copied.items()]
        out.append("  wrote " + (", ".join(f"{t} {n}" for t, n in sorted(self.written.items())) or "nothing"))
        out.append("  copied " + (", ".join(f"{t} {n}" for t, n in sorted(self.copied.items())) or "nothing"))
        return out


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise InputError("silica bag needs rosbags: pip install 'silica[ros]'", code="missing_dependency") from exc
    return AnyReader, Writer, StoragePlugin, Stores, get_typestore


def _connections(reader, topic: str, types: tuple, role: str) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(reader.topics.items())) or "no topics"
        raise InputError(f"{role} topic {topic!r} is not in the bag; it has {have}", code="missing_topic")
    bad = sorted({c.msgtype for c in conns} - set(types))
    if bad:
        raise InputError(f"{role} topic {topic} is {', '.join(bad)}, expected {' or '.join(types)}",
                         code="bad_topic_type")
    return conns


class _Keys:
    """Names a message ``(topic, bag time, n-th at that time)`` the same way in both passes."""

    def __init__(self):
        self._seen: Counter = Counter()

    def __call__(self, topic: str, t: int) -> tuple:
        self._seen[topic, t] += 1
        return topic, t, self._seen[topic, t]


class _Output:
    """The MCAP being written: output topics made on first use, input connections copied through."""

    def __init__(self, writer, ts, reader, summary: Summary, outputs: set):
        self.writer, self.ts, self.reader, self.summary, self.outputs = writer, ts, reader, summary, outputs
        self._conns: dict = {}
        self._cache: dict = {}

    def _conn(self, topic: str, msgtype: str, src=None):
        key = (topic, msgtype)
        if key not in self._conns:
            digest = getattr(src, "digest", "") if src is not None else ""
            if src is not None and self.reader.is2 and digest.startswith("RIHS01_") and src.msgdef.data:
                self._conns[key] = self.writer.add_connection(
                    topic, msgtype, msgdef=src.msgdef.data, rihs01=digest,
                    offered_qos_profiles=getattr(src.ext, "offered_qos_profiles", ()))
            else:  # the bag's own definitions where it has them (a ROS 2 bag without hashes), else ROS 2's
                own = src is not None and self.reader.is2 and msgtype in self.reader.typestore.fielddefs
                self._conns[key] = self.writer.add_connection(topic, msgtype,
                                                              typestore=self.reader.typestore if own else self.ts)
        return self._conns[key]

    def copy(self, conn, t: int, raw) -> None:
        if conn.topic in self.summary.not_copied:
            return
        if conn.topic in self.outputs:  # e.g. a bag this command wrote before
            self.summary.not_copied[conn.topic] = "an output topic of this run: replaced, not copied"
            return
        try:
            data = raw if self.reader.is2 else self._from_ros1(conn.msgtype, raw)
            out = self._conn(conn.topic, conn.msgtype, conn)
        except Exception as exc:  # a type the ROS 2 store lacks, or a definition rosbags cannot write
            self.summary.not_copied[conn.topic] = f"{conn.msgtype}: {exc}"
            return
        self.writer.write(out, t, data)
        self.summary.copied[conn.topic] += 1

    def _from_ros1(self, msgtype: str, raw):
        from rosbags.convert.converter import migrate_message

        msg = self.reader.deserialize(raw, msgtype)
        return self.ts.serialize_cdr(migrate_message(self.reader.typestore, self.ts, msgtype, msgtype, self._cache,
                                                     msg), msgtype)

    def write(self, topic: str, msgtype: str, t: int, fields: dict) -> None:
        msg = m.build_message(self.ts.types, msgtype, fields)
        self.writer.write(self._conn(topic, msgtype), t, self.ts.serialize_cdr(msg, msgtype))
        self.summary.written[topic] += 1


def _reason(exc: SilicaError) -> str:
    text = f"{exc.code}: {exc}"
    return text if len(text) <= 240 else text[:237] + "..."


def _scan(reader, conns) -> dict:
    """Pass 1: ``topic -> [(key, header stamp ns, message or None)]`` (camera infos are kept, images not)."""
    keys, found = _Keys(), {}
    for conn, t, raw in reader.messages(connections=conns):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise InputError(f"cannot decode the {conn.msgtype} on {conn.topic} at bag time {t} ns: {exc}",
                             code="bad_message") from exc
        keep = msg if conn.msgtype == INFO_TYPE else None
        found.setdefault(conn.topic, []).append((keys(conn.topic, t), m.Header.of(msg.header).ns, keep))
    return found


class BagJob:
    """An opened, checked and paired recording: ``with BagJob(src, dst, opts) as job: job.run(backend)``.

    Opening reads the stamps (pass 1) and refuses a bad input before any model is loaded or stream opened.
    """

    def __init__(self, src, dst, opts: BagOptions):
        AnyReader, self._Writer, self._StoragePlugin, Stores, get_typestore = _rosbags()
        self.src, self.dst, self.opts = Path(src), Path(dst), opts
        if opts.copy not in COPY_MODES:
            raise InputError(f"copy must be one of {', '.join(COPY_MODES)}", code="bad_parameter")
        if opts.ros_distro not in ROS_DISTROS:
            raise InputError(f"ros distro must be one of {', '.join(ROS_DISTROS)}, not {opts.ros_distro!r}",
                             code="bad_parameter")
        roles = {"--color": opts.color, "--depth": opts.depth, "--info": opts.info}
        same = [r for r, t in roles.items() if list(roles.values()).count(t) > 1]
        if same:
            raise InputError(f"{' and '.join(same)} name the same topic {roles[same[0]]!r}: colour, depth and camera "
                             "info are three topics", code="bad_parameter")
        if not opts.slop_s >= 0:
            raise InputError(f"slop must be >= 0 seconds, got {opts.slop_s}", code="bad_parameter")
        if not self.src.exists():
            raise InputError(f"{self.src}: no such bag", code="missing_bag")
        if self.dst.exists():
            raise InputError(f"{self.dst} exists; choose a new output path (nothing is overwritten)",
                             code="output_exists")
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        try:
            self.reader = AnyReader([self.src], default_typestore=self.ts)
            self.reader.open()
        except Exception as exc:
            raise InputError(f"cannot read {self.src} as a bag (a rosbag2 directory or .mcap, or a ROS 1 .bag): "
                             f"{exc}", code="bad_bag") from exc
        try:
            self._pair()
        except BaseException:
            self.reader.close()
            raise

    def __enter__(self) -> "BagJob":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
            self.reader = None

    def _pair(self) -> None:
        opts, reader = self.opts, self.reader
        self.color_c = _connections(reader, opts.color, IMAGE_TYPES, "colour")
        self.depth_c = _connections(reader, opts.depth, IMAGE_TYPES, "depth")
        self.info_c = _connections(reader, opts.info, (INFO_TYPE,), "camera info")
        found = _scan(reader, self.color_c + self.depth_c + self.info_c)
        color, depth, infos = (found.get(t, []) for t in (opts.color, opts.depth, opts.info))
        if not infos:
            raise InputError(f"camera info topic {opts.info} has no messages: no intrinsics for the point cloud",
                             code="missing_camera_info")
        self.summary = Summary(len(color), len(depth), len(infos))
        pairing = pair_by_stamp([(k, s) for k, s, _ in color], [(k, s) for k, s, _ in depth],
                                int(round(opts.slop_s * 1e9)))
        self.summary.paired = len(pairing.pairs)
        self.summary.unused_depth = len(pairing.unpaired_depth)
        if pairing.unpaired_color:
            reason = f"no depth frame within {opts.slop_s:g} s of the colour stamp"
            self.summary.skipped[reason] = len(pairing.unpaired_color)
        self.infos = sorted(infos, key=lambda x: x[1])
        self.partner = {}
        for ck, dk, _ in pairing.pairs:
            self.partner[ck], self.partner[dk] = dk, ck
        self.is_color = {k for k, _, _ in color}

    def run(self, backend) -> Summary:
        """Pass 2: copy, compute every pair with ``backend`` (entered), write ``dst``; returns the counts.

        When no frame could be processed, ``dst`` is not left behind; when some failed, its metadata says so
        (``custom_data: silica.partial``). An error on the way removes what was written."""
        opts, reader, summary = self.opts, self.reader, self.summary
        info_stamps = [s for _, s, _ in self.infos]
        wanted = self.color_c + self.depth_c
        transforms = [c for c in reader.connections if c.topic in TRANSFORM_TOPICS]
        copied = {"inputs": wanted + self.info_c + transforms, "all": list(reader.connections), "none": []}[opts.copy]
        reads = list({id(c): c for c in copied + wanted}.values())
        copy_ids = {id(c) for c in copied}
        try:
            self._write(backend, reads, copy_ids, info_stamps)
        except BaseException:
            shutil.rmtree(self.dst, ignore_errors=True)  # never a bag without its metadata left behind
            raise
        if summary.processed == 0:  # nothing of this run's own: no output bag
            shutil.rmtree(self.dst, ignore_errors=True)
            summary.written.clear()
            summary.copied.clear()
        elif opts.ros_distro == "humble":
            _humble_metadata(self.dst / "metadata.yaml")
        return summary

    def _write(self, backend, reads, copy_ids, info_stamps) -> None:
        opts, reader, summary = self.opts, self.reader, self.summary
        version = 8 if opts.ros_distro == "humble" else ROS_DISTROS[opts.ros_distro]  # 8: QoS as Humble writes it
        with _progress(summary.paired, opts.progress) as bar, \
                self._Writer(self.dst, version=version, storage_plugin=self._StoragePlugin.MCAP) as writer:
            out = _Output(writer, self.ts, reader, summary, {_topic(opts, n) for n in opts.outputs})
            keys, pending = _Keys(), {}
            for conn, t, raw in reader.messages(connections=reads):
                key = keys(conn.topic, t)
                if id(conn) in copy_ids:
                    out.copy(conn, t, raw)
                if key not in self.partner:
                    continue
                pending[key] = reader.deserialize(raw, conn.msgtype)
                if self.partner[key] not in pending:
                    continue
                ck, dk = (key, self.partner[key]) if key in self.is_color else (self.partner[key], key)
                color_msg, depth_msg = pending.pop(ck), pending.pop(dk)
                info = self.infos[nearest(info_stamps, m.Header.of(color_msg.header).ns)][2]
                _compute(out, backend, opts, color_msg, depth_msg, info, ck[1], summary)
                bar.update(1)
            if summary.failed:  # marked: some paired frames have no outputs
                writer.set_custom_data("silica.partial", f"{sum(summary.failed.values())} of {summary.paired} paired "
                                                         "frames failed")
            writer.set_custom_data("silica.summary", json.dumps(summary.to_dict()))


def _humble_metadata(path: Path) -> None:
    """Rewrite a version 8 metadata.yaml as the version 5 Humble's rosbag2 writes and reads (QoS profiles as a
    string already; no type hashes or distro name); Jazzy and Kilted read version 5 too."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    doc = yaml.load(path.read_text())
    info = doc["rosbag2_bagfile_information"]
    info["version"] = 5
    info.pop("ros_distro", None)
    for t in info["topics_with_message_count"]:
        t["topic_metadata"].pop("type_description_hash", None)
    with path.open("w") as f:
        yaml.dump(doc, f)


def process_bag(src, dst, backend, opts: BagOptions) -> Summary:
    """Read ``src``, compute every pair with ``backend`` (an entered backend), write ``dst``; the counts."""
    with BagJob(src, dst, opts) as job:
        return job.run(backend)


def _topic(opts: BagOptions, name: str) -> str:
    return f"{opts.prefix.rstrip('/')}/{name}"


def _compute(out: _Output, backend, opts: BagOptions, color, depth, info, t: int, summary: Summary) -> None:
    try:
        frame = read_frame(color, depth, info, rectified=opts.rectified)
        res = backend.process(frame)
        msgs = output_messages(frame, res, outputs=opts.outputs, depth_encoding=opts.depth_encoding,
                               point_stride=opts.point_stride, point_color=opts.point_color)
    except SilicaError as exc:
        summary.failed[_reason(exc)] += 1
        return
    if res.alignment is not None and not res.alignment.ok:
        summary.alignment_refused[res.alignment.reason] += 1
    for name, fields in msgs.items():
        out.write(_topic(opts, name), OUTPUT_TYPES[name], t, fields)
    summary.processed += 1


class _NoBar:
    def __enter__(self) -> "_NoBar":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def update(self, n: int) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, unit="frame", desc="silica bag")
