"""The page's key handling, sent to each browser as a script (viser's RunJavascriptMessage).

viser's camera moves on W/A/S/D/Q/E and orbits on the arrow keys (a `document` keydown
listener that reads `event.code`), whatever else the key does. In this UI W/A/S/D drive the
robot (viser commands with hotkeys, matched on `event.key` by Mantine's useHotkeys), so a press
drove and moved the camera at once, and an arrow key on a focused slider both stepped the
slider and orbited the view. The script:

- while this client operates (`teleop`), stops a teleop key's event before any page listener
  sees it and dispatches a copy with the same `key` and no `code`: the hotkeys still match it,
  the camera ignores it. Keys typed into a text field are left alone.
- stops arrow keys whose target is a panel control (not the page body, not the canvas) from
  reaching `document`, after the control itself (React listens at its root, below `html`)
  handled them.

Sent again on every role change; the listeners are installed once per page and read the
current `teleop` flag.
"""

from __future__ import annotations

TELEOP_KEY_CODES = ("KeyW", "KeyA", "KeyS", "KeyD")

_SCRIPT = """
(function () {
  var state = window.__wheelieKeys || (window.__wheelieKeys = { installed: false });
  state.teleop = __TELEOP__;
  if (state.installed) return;
  state.installed = true;
  var teleopCodes = new Set(__CODES__);
  var arrows = new Set(["ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);
  function typing(t) {
    return t instanceof HTMLElement &&
      (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.tagName === "SELECT" ||
       t.isContentEditable);
  }
  function relay(e) {
    if (!e.isTrusted || !state.teleop || !teleopCodes.has(e.code) || typing(e.target)) return;
    e.stopImmediatePropagation();
    e.preventDefault();
    state.relayed = (state.relayed || 0) + 1;
    e.target.dispatchEvent(new KeyboardEvent(e.type, {
      key: e.key, code: "", bubbles: true, cancelable: true, repeat: e.repeat,
      ctrlKey: e.ctrlKey, metaKey: e.metaKey, shiftKey: e.shiftKey, altKey: e.altKey
    }));
  }
  window.addEventListener("keydown", relay, true);
  window.addEventListener("keyup", relay, true);
  document.documentElement.addEventListener("keydown", function (e) {
    var t = e.target;
    if (!arrows.has(e.code) || !(t instanceof Element)) return;
    if (t === document.body || t === document.documentElement || t.tagName === "CANVAS") return;
    e.stopPropagation();
  });
})();
"""


def keys_script(teleop: bool) -> str:
    """The script for one client: `teleop` True while it holds the operator role."""
    codes = "[" + ", ".join(f'"{c}"' for c in TELEOP_KEY_CODES) + "]"
    return _SCRIPT.replace("__TELEOP__", "true" if teleop else "false").replace("__CODES__", codes)
