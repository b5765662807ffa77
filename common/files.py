"""Files that survive a kill: what a process killed at any moment (kill -9) leaves behind.

- atomic_write: a whole file or nothing (temporary file, fsync, os.replace, fsync of the folder):
  for files written in one go (summaries, figures, parameters, keys).
- LineFile: a text file appended to as a run goes, in whole lines only. Each flush is one
  write(2) of whole lines, and no line crosses a 4 KiB page: Linux stops a write that a fatal
  signal interrupts at a page boundary, never inside a page, so a killed writer leaves the file
  ending in a whole line. Where a line would cross a page a comment line (`#` and spaces) pads
  the page; readers of TUM and EuRoC files skip comment lines (evo does, and so do ours).
  Formats that must not hold comment lines (EuRoC's data.csv) are written without the padding:
  there a kill inside a write(2) can cut the last line, and only at a page boundary, which is
  how a reader tells a cut line from a last line without its newline (cut_at_page).
- The run manifest (manifest.json): written last, atomically, when a run folder is complete. It
  lists every file of the folder (names only, so that two runs of one seed write the same
  manifest); is_complete() is how a campaign or a user tells a finished run from one that was
  killed (a folder without it, or with a listed file missing).
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from common.errors import SflyError

PAGE_BYTES = 4096
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "sfly-run/1"
_UMASK = os.umask(0)
os.umask(_UMASK)              # (read once, at import: os.umask can only be read by setting it)


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes | str, *, mode: int | None = None, fsync: bool = True) -> Path:
    """Write `data` to `path` whole or not at all; `mode` (e.g. 0o600) is set before the data
    goes in. An OSError becomes one SflyError naming the file."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            os.fchmod(fd, mode if mode is not None else 0o666 & ~_UMASK)   # mkstemp's 0600 otherwise
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        tmp = None
        if fsync:
            fsync_dir(path.parent)
    except OSError as exc:
        raise SflyError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return path


def save_figure(fig, path: Path, **savefig_kw) -> Path:
    """A matplotlib figure saved whole or not at all (its format from the file's suffix)."""
    import io
    buf = io.BytesIO()
    savefig_kw.setdefault("format", Path(path).suffix.lstrip(".") or "png")
    fig.savefig(buf, **savefig_kw)
    return atomic_write(Path(path), buf.getvalue(), fsync=False)


class LineFile:
    """A text file of lines appended as they come: `add` keeps a line (with its newline),
    `flush` writes the kept lines in one write(2), no line across a page. `header` lines go in
    with the first flush: the file exists only once it has a record (a header alone is what evo
    refuses). `comment`: the character readers skip lines by."""

    def __init__(self, path: Path, header: str = "", comment: str = "#", pad_pages: bool = True):
        self.path = Path(path)
        self.pad_pages = pad_pages          # False: a file format that must hold no comment lines
                                            # but its header (a cut then ends the file at a page)
        self.lines = 0                      # records flushed (header and padding not counted)
        self._header = header
        self._comment = comment
        self._kept: list[str] = []
        self._fd: int | None = None         # None: not created yet; -1: closed
        self._pos = 0

    def add(self, text: str) -> None:
        """One line or several, each ending in a newline."""
        if text.count("\n") == 1 and text.endswith("\n"):
            self._kept.append(text)
        else:
            self._kept.extend(text.splitlines(keepends=True))

    def create(self) -> None:
        """Create the file now, with its header (for formats where a header alone is a valid,
        empty file, as a EuRoC data.csv)."""
        if self._fd is None:
            self._open()
            self._write([self._header] if self._header else [])

    def _open(self) -> None:
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise SflyError(f"cannot open {self.path}: {exc.strerror or exc}") from None

    def flush(self) -> None:
        if not self._kept:
            return
        if self._fd == -1:
            raise SflyError(f"{self.path} is closed")
        lines, self._kept = self._kept, []
        n = len(lines)
        if self._fd is None:
            self._open()
            if self._header:
                lines.insert(0, self._header)
        self._write(lines)
        self.lines += n

    def _write(self, lines: list[str]) -> None:
        out, pos = [], self._pos
        for line in lines:
            b = line.encode("utf-8")
            room = PAGE_BYTES - pos % PAGE_BYTES
            if self.pad_pages and room < len(b) <= PAGE_BYTES:      # (a longer line cannot be kept in one page)
                pad = room if room >= 2 else room + PAGE_BYTES
                out.append(self._comment.encode() + b" " * (pad - 2) + b"\n")
                pos += pad
            out.append(b)
            pos += len(b)
        data = memoryview(b"".join(out))
        try:
            while data:
                data = data[os.write(self._fd, data):]
        except OSError as exc:
            raise SflyError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        self._pos = pos

    def close(self) -> None:
        if self._fd == -1:
            return
        self.flush()
        if self._fd is not None:
            os.close(self._fd)
        self._fd = -1

    @property
    def closed(self) -> bool:
        return self._fd == -1


def cut_at_page(size_bytes: int, last_line: str) -> bool:
    """Whether a file's last line, without its newline, is one a writer killed in a write(2)
    left cut: such a cut ends the file at a page boundary."""
    return not last_line.endswith("\n") and size_bytes > 0 and size_bytes % PAGE_BYTES == 0


# --------------------------------------------------------------------------- the run manifest
def write_manifest(folder: Path, *, command: str, extra: dict | None = None) -> Path:
    """manifest.json: every file under `folder` (but itself), written last and atomically. Call
    it when everything else of the run folder is closed."""
    folder = Path(folder)
    files = [p.relative_to(folder).as_posix() for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name != MANIFEST and not p.name.endswith(".tmp")]
    body = {"format": MANIFEST_FORMAT, "complete": True, "command": command, "files": files} | (extra or {})
    return atomic_write(folder / MANIFEST, json.dumps(body, indent=1) + "\n")


def is_complete(folder: Path) -> tuple[bool, str]:
    """(True, "") when `folder` holds a manifest and every file it lists; else (False, why) in
    one line."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        return False, f"{folder}: no {MANIFEST}, the run did not finish"
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
        files = m["files"]
        if m.get("format") != MANIFEST_FORMAT or not isinstance(files, list) \
                or not all(isinstance(n, str) for n in files):
            raise ValueError("not an sfly run manifest")
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        return False, f"{path}: unreadable ({exc})"
    for name in files:
        if not (folder / name).is_file():
            return False, f"{folder}: {name} is listed in {MANIFEST} but missing"
    return True, ""
