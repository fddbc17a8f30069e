"""The browser UI (viser): a view of the sim loop that writes commands into its command path.

`web.ui.start_ui(loop, host, port)` serves it; see web/ui.py. Nothing here touches the sim or the
controller: every control builds a `server.commands` object and calls `loop.submit(cmd)`.
"""


class WebError(Exception):
    """Base of the web package's errors."""
