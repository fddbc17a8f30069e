"""Teleop under attack: a flood from another session, and e-stops from anyone (issue figures).

    .venv/bin/python -m bench.teleop_flood [--profile open|secure|both] [--flood-s 60]
        [--estop-trials 60]

The scenario of tests/bridge/test_hostile.py (tests/bridge/hostile_rig.py), run longer: a bridge
(wip7 twin, the stand-in controller) and its peers in the profile; the leaseholder drives at
50 Hz while `operator2` floods 5000 msg/s of 16 KB payloads for --flood-s: every mode seen, the
loop's ticks/s, the I/O process's RSS (start, peak, end), the flood's commands dropped. Then
--estop-trials e-stops (leaseholder after a seq jump by another session, another operator, the
observer), half of them under the flood: send → the bridge's `stop_since`, p50/p99/max [ms].
Prints one JSON line per profile.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "bridge"))

import bridge_harness as h  # noqa: E402
import hostile_rig as hr  # noqa: E402


def run(profile: str, flood_s: float, n_estops: int) -> dict:
    with tempfile.TemporaryDirectory() as work:
        rig = hr.Rig(profile, Path(work))
        lease = rig.peer(hr.LEASEHOLDER)
        others = [rig.peer(hr.OTHER), rig.peer(hr.OBSERVER, token=False)]
        try:
            time.sleep(0.2)
            rig.arm(lease)
            flood = hr.measure_flood(rig, flood_s)
            others[0].send("heartbeat", seq=10**12)
            quiet = hr.estop_trials(rig, lease, [lease, *others], n_estops // 2)
            flooder = rig.flood()
            try:
                loud = hr.estop_trials(rig, lease, [lease, *others], n_estops - n_estops // 2)
            finally:
                h.stop(flooder)
        finally:
            for peer in (lease, *others):
                peer.close()
            rig.close()
    every = quiet + loud
    return {
        **flood,
        "estop_ms": {
            "n": len(every),
            "p50": hr.percentile(every, 50),
            "p99": hr.percentile(every, 99),
            "max": max(every),
            "flood_p99": hr.percentile(loud, 99),
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", choices=("open", "secure", "both"), default="both")
    parser.add_argument("--flood-s", type=float, default=60.0)
    parser.add_argument("--estop-trials", type=int, default=60)
    args = parser.parse_args()
    for profile in ("open", "secure") if args.profile == "both" else (args.profile,):
        print(json.dumps(run(profile, args.flood_s, args.estop_trials)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
