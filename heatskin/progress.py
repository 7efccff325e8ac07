"""Job and batch status updates drawn as one terminal line, redrawn in place."""

from typing import Any, TextIO

BAR_WIDTH = 30


def bar_line(label: str, fraction: float) -> str:
    """ "label      [#########.....]  30.0%": a stage or status and how far it is."""
    filled = int(BAR_WIDTH * fraction)
    return f"{label:<10} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {100 * fraction:5.1f}%"


def progress_line(update: dict[str, Any]) -> str | None:
    """The line an update draws, or None for a job that failed or was canceled (its error says
    the rest, so no bar is left claiming progress)."""
    if "counts" in update:
        counts = update["counts"]
        total = sum(counts.values())
        finished = total - counts.get("queued", 0) - counts.get("running", 0)
        failed = counts.get("failed", 0) + counts.get("canceled", 0)
        label = f"batch {finished}/{total}" + (f", {failed} failed" if failed else "")
        fraction = finished / total if total else 1.0
    elif update["status"] == "queued":
        label, fraction = f"queued #{(update.get('queue_position') or 0) + 1}", 0.0
    elif update["status"] == "running":
        label, fraction = update.get("stage") or "running", float(update.get("progress") or 0)
    elif update["status"] == "succeeded":
        label, fraction = "done", 1.0
    else:
        return None
    return bar_line(label, fraction)


class ConsoleProgress:
    """A `Progress` callback for a terminal: each distinct line drawn once, over the last one;
    notes (ids, skipped files) and whatever is printed after `close` start on a line of their own.
    """

    def __init__(self, stream: TextIO, quiet: bool = False) -> None:
        self.stream = stream
        self.quiet = quiet
        self.drawn = ""
        self.line_open = False

    def __call__(self, update: dict[str, Any]) -> None:
        line = progress_line(update)
        if self.quiet or line == self.drawn:
            return
        if line is None:
            self.close()
            return
        self.stream.write(f"\r{line:<{len(self.drawn)}}")
        self.stream.flush()
        self.drawn, self.line_open = line, True

    def note(self, text: str) -> None:
        """A message on its own line (nothing when quiet)."""
        if self.quiet:
            return
        self.close()
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the progress line, so the next output starts on a fresh one."""
        if self.line_open:
            self.stream.write("\n")
            self.stream.flush()
        self.line_open = False
