"""A client's panel that raises in its update is logged at WARNING with the traceback and is
rebuilt at the next GUI update, so it keeps showing the loop (issue 19: an operator's panel
froze for ~25 min with the error logged only at DEBUG). The other client's panel is untouched.
"""

from __future__ import annotations

import logging

import pytest
from webkit import WireClient, wait_for

from server import commands as cmds

pytestmark = pytest.mark.e2e


def test_a_failing_panel_is_logged_and_recovers(ui, sim_loop, caplog):
    a, b = WireClient(ui.url), None
    try:
        assert wait_for(lambda: len(ui.ui.client_ids()) == 1, 10)
        b = WireClient(ui.url)
        assert wait_for(lambda: len(ui.ui.client_ids()) == 2, 10)
        a_id, b_id = ui.ui.client_ids()
        broken = ui.ui.panels[a_id]
        other = ui.ui.panels[b_id]

        def fail_once(*_args, **_kwargs):
            broken.update = None  # only this call fails; the rebuilt panel is a new object
            raise RuntimeError("panel update bug")

        broken.update = fail_once
        with caplog.at_level(logging.WARNING, logger="web.ui"):
            assert wait_for(lambda: ui.ui.panels[a_id] is not broken, 10), "never rebuilt"
        records = [r for r in caplog.records if "rebuilding" in r.getMessage()]
        assert records and records[0].levelno == logging.WARNING, caplog.text
        assert records[0].exc_info and "panel update bug" in str(records[0].exc_info[1])

        # Both panels follow the loop again: sim time shows up in their diagnostics.
        sim_loop.submit(cmds.Resume())
        t0 = sim_loop.snapshot().t_s
        assert wait_for(lambda: sim_loop.snapshot().t_s > t0 + 0.2, 10)
        t1 = sim_loop.snapshot().t_s
        sim_loop.submit(cmds.Pause())

        def shows_time_after(panel, t_s):
            text = panel.diag_md.content
            return text.startswith("**t** ") and float(text.split()[1]) >= t_s

        assert wait_for(lambda: shows_time_after(ui.ui.panels[a_id], t1), 10), ui.ui.panels[
            a_id
        ].diag_md.content[:60]
        assert ui.ui.panels[b_id] is other, "the healthy panel was rebuilt too"
        assert wait_for(lambda: shows_time_after(other, t1), 10)
    finally:
        a.close()
        if b is not None:
            b.close()
