"""node_runtime.RateLimitedLog: one line per key per interval, the suppressed count on the next line (on a fake
clock)."""

from ccisac_msgs_py import node_runtime
from ccisac_msgs_py.node_runtime import RateLimitedLog


class _Logger:
    def __init__(self):
        self.lines = []

    def warning(self, text):
        self.lines.append(("warning", text))

    def error(self, text):
        self.lines.append(("error", text))


def test_one_line_per_key_per_interval_with_the_suppressed_count(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(node_runtime.time, "monotonic", lambda: now[0])
    log = _Logger()
    rlog = RateLimitedLog(log, interval_s=5.0)
    for _ in range(4):
        rlog.error("/a", "cannot record /a")
    rlog.warn("/b", "rejected /b")  # another key has its own interval
    now[0] += 4.9
    rlog.error("/a", "cannot record /a")
    assert log.lines == [("error", "cannot record /a"), ("warning", "rejected /b")]
    now[0] += 0.1
    rlog.error("/a", "cannot record /a")
    assert log.lines[-1] == ("error", "cannot record /a (4 similar suppressed)")
    now[0] += 5.0
    rlog.error("/a", "cannot record /a")
    assert log.lines[-1] == ("error", "cannot record /a")  # nothing suppressed since
