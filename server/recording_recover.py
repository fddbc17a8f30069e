"""`wheelie recover FILE...`: rewrite a recording that a killed process left without its summary.

A recorder flushes a complete chunk every 0.5 s, so a file cut by SIGKILL, a power loss or a full
disk holds everything up to its last flush, but no summary: mcap's default reader
(`make_reader`, the `mcap` CLI's `info`) and tools that seek need one. `recover` reads the file
record by record up to its last complete chunk (CRCs checked) and writes every schema, channel,
message (log time, publish time and sequence number kept), metadata record and attachment to a
new file with a summary, chunk and message indexes; then it replaces the original (or writes
`--out`). It adds a `wheelie.recovery` metadata record: how many bytes were unreadable.

Exit status: 0 recovered (or already complete), 2 not an MCAP file / unreadable.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from server.recording import CHUNK_SIZE_BYTES, ReadReport, RecordingError, scan


@dataclass
class Recovery:
    """What `recover` did: the source's read report, where it wrote, whether it had to."""

    report: ReadReport
    out: Path
    rewritten: bool

    def describe(self) -> str:
        if not self.rewritten:
            return f"{self.report.path}: complete (it has its summary); nothing to do"
        r = self.report
        return (
            f"{r.path}: recovered {r.messages} messages ({r.span_s:.2f} s of wall time) into "
            f"{self.out}; {r.lost_bytes} of {r.size_bytes} bytes at the end were unreadable "
            f"(an unfinished chunk: {r.error or 'end of file'})"
        )


def recover(path: Path | str, out: Path | str | None = None, force: bool = False) -> Recovery:
    """Rewrite `path` with its summary (into `out`, default: in place through a temporary file).
    A complete file is left alone unless force. Raises RecordingError (NotMcapError) when the
    file is not MCAP, or has nothing to recover."""
    path = Path(path)
    probe = scan(path, on_message=lambda *_: None)  # the records but no messages: a first look
    if probe.report.complete and not force:
        return Recovery(probe.report, path, rewritten=False)
    if probe.report.read_bytes == 0:
        raise RecordingError(f"{path}: {probe.report.error}: nothing to recover")
    target = Path(out) if out is not None else path
    temporary = target.with_name(target.name + ".recovering")
    try:
        report = _rewrite(path, temporary, probe.header_profile)
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    return Recovery(report, target, rewritten=True)


def _rewrite(path: Path, out: Path, profile: str) -> ReadReport:
    """Every record of `path` into a new file with summary and indexes, streamed (a long
    session's messages never all in memory); schema and channel ids are renumbered as the
    writer assigns them, on first use."""
    with open(out, "wb") as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile=profile, library="wheelie recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}

        def copy(schema: Schema | None, channel: Channel, message: Message) -> None:
            if channel.id not in channel_ids:
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schema_ids.get(channel.schema_id, 0),
                    dict(channel.metadata),
                )
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )

        contents = scan(path, copy)
        for a in contents.attachments:
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for record in contents.metadata:
            writer.add_metadata(record.name, dict(record.metadata))
        writer.add_metadata("wheelie.recovery", _recovery_metadata(contents.report))
        writer.finish()
    return contents.report


def _recovery_metadata(report: ReadReport) -> dict[str, str]:
    return {
        "recovered": datetime.now().astimezone().isoformat(),
        "source_bytes": str(report.size_bytes),
        "unreadable_bytes": str(report.lost_bytes),
        "messages": str(report.messages),
        "stopped_at": report.error or "",
    }


# --- `wheelie recover` --------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE", help=".mcap recordings (runs/...)")
    parser.add_argument("--out", default=None, help="write the recovered file here (one FILE only)")
    parser.add_argument(
        "--force", action="store_true", help="rewrite a complete file too (it gets new indexes)"
    )


def main(args: argparse.Namespace) -> int:
    if args.out is not None and len(args.files) != 1:
        print("wheelie recover: --out takes one FILE", file=sys.stderr)
        return 2
    status = 0
    for file in args.files:
        try:
            print(recover(file, args.out, args.force).describe())
        except (RecordingError, OSError) as exc:
            print(f"wheelie recover: {exc}", file=sys.stderr)
            status = 2
    return status
