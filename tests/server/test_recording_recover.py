"""A `wheelie run` killed by SIGKILL mid-run: its file has no summary (mcap's default reader
fails on it), replay reads it and says how much it recovered, `wheelie recover` rewrites it with
its summary, and then mcap's reader reads every message, decoded with the file's schemas."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from server.recording import read_file
from server.recording_recover import recover
from server.replay import Recording

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]


class _Json(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema):
        return json.loads if message_encoding == "json" else None


def _killed_run(out: Path, min_bytes: int = 150_000) -> Path:
    """`wheelie run` on wip7, SIGKILLed once its recording has flushed min_bytes."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "run",
            "--robot",
            "wip7",
            "--scenario",
            "goal",
            "--out",
            str(out),
            "--no-progress",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    path = out / "run.mcap"
    try:
        deadline = time.monotonic() + 60
        while not (path.is_file() and path.stat().st_size >= min_bytes):
            assert proc.poll() is None, "the run ended before it was killed"
            assert time.monotonic() < deadline, "the run recorded too little in 60 s"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    return path


def test_sigkill_mid_run_then_recover_reads_every_message(tmp_path):
    path = _killed_run(tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()  # killed mid-run indeed
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 — any reader error
        list(make_reader(f).iter_messages())  # no summary: the default reader gives up

    before = read_file(path)
    assert not before.report.complete and before.report.messages > 300
    assert before.counts["/state"] > 100 and before.run["robot"] == "wip7"
    replay = Recording(path)  # replay plays what is there, and says so
    assert replay.truncation and "recovered" in replay.truncation
    assert "wheelie recover" in replay.truncation
    assert len(replay.t_s) == before.counts["/state"]

    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "recover", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert f"recovered {before.report.messages} messages" in done.stdout

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), _Json()])
        summary = reader.get_summary()
        decoded = list(reader.iter_decoded_messages(log_time_order=False))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    assert summary.statistics.message_count == len(decoded) == before.report.messages
    assert {t: n for t, n in before.counts.items()} == _counts(decoded)
    by_topic: dict[str, list[int]] = {}
    for _, channel, message, _ in decoded:
        by_topic.setdefault(channel.topic, []).append(message.sequence)
    assert all(seq == list(range(1, len(seq) + 1)) for seq in by_topic.values())  # kept
    assert {"wheelie.run", "wheelie.parameters", "wheelie.recovery"} <= set(metadata)
    assert "wheelie.metrics" not in metadata  # the run never finished
    assert attachments == ["wip7.xml", "robot.toml", "scenarios/goal.toml", "foxglove-layout.json"]
    assert read_file(path).report.complete
    assert not recover(path).rewritten  # complete now: nothing to do


def _counts(decoded) -> dict[str, int]:
    out: dict[str, int] = {}
    for _, channel, _, _ in decoded:
        out[channel.topic] = out.get(channel.topic, 0) + 1
    return out


def test_recover_refuses_what_is_not_mcap(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording")
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "recover", str(junk)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "not an MCAP file" in done.stderr
