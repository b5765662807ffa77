"""`sfly params`: export and import a vehicle's parameters as a QGroundControl .params file,
over a live MAVLink link (the parameter protocol) or offline on a vehicle's persisted state.

    sfly params export FILE --link URL [--sysid N] [--compid N] [--timeout S]
    sfly params export FILE --state PATH
    sfly params import FILE --link URL [--sysid N] [--timeout S]
    sfly params import FILE --state PATH

  export  fetch every parameter (PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for
          any that did not arrive) and write FILE.
  import  set every parameter of FILE (PARAM_SET, checked against the PARAM_VALUE echo),
          report the refused ones with their reasons; exit status 1 if any was refused.
  --link URL     the vehicle link (common/links.py URLs: udpout:HOST:PORT, udpin:HOST:PORT,
                 tcp:HOST:PORT, a serial device[,baud]); e.g. udpin:0.0.0.0:14550 for an FCU
                 sending to the GCS port (close QGroundControl first: one listener a port)
  --state PATH   a vehicle's persisted parameter file (JSON, autopilot/params.py), read or
                 written without any vehicle running
  --sysid N      the vehicle (default: export the first that answers; import the file's
                 Vehicle-Id)
  --compid N     its component (default 1, the autopilot)
  --timeout S    export: give up after S seconds (default 10); import: seconds to wait for
                 each echo, three tries (default 0.5)

QGroundControl's format (ParameterManager::writeParametersToStream): comment lines starting
with '#' (the header names the vehicle, the stack and the column names), then one
tab-separated line per parameter: Vehicle-Id, Component-Id, Name, Value, Type, where Type is
the MAV_PARAM_TYPE number (6 INT32, 9 REAL32). QGC writes floats with 18 decimals; so does
this, unless that would not read back as the same number.
"""
from __future__ import annotations

import argparse
import logging
import math
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import development as mavlink

from common.errors import SflyError

log = logging.getLogger("sfly.params")

CLIENT_SYSID = 255                                   # a ground station's ids
CLIENT_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER   # 190
INT_TYPES = (mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
             mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32)
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
COLUMNS = "Vehicle-Id Component-Id Name Value Type"
LIST_RETRY_S = 1.0          # resend PARAM_REQUEST_LIST while nothing has come back
GAP_S = 0.3                 # this long without a PARAM_VALUE: ask for the missing ones by index
READ_BATCH = 10             # missing indices asked for at once
READ_TRIES = 5              # per missing index


class ParamsFileError(SflyError):
    """A .params file cannot be read or written; the message names the file and line."""


@dataclass(frozen=True)
class ParamRow:
    sysid: int
    compid: int
    name: str
    value: float | int
    type: int
    line: int = 0            # line in the file it came from (0: not from a file)


# --------------------------------------------------------------------------- the file format
def format_value(value: float | int, param_type: int) -> str:
    if param_type in INT_TYPES:
        return str(int(value))
    s = f"{float(value):.18f}"
    return s if float(s) == float(value) else repr(float(value))


def write_params_file(path: Path | str, rows: list[ParamRow], *, sysid: int,
                      stack: str = "sfly-hil", vehicle: str = "Multi-Rotor") -> None:
    """Write rows in QGroundControl's .params format, sorted as QGC sorts (component, name)."""
    path = Path(path)
    lines = [f"# Onboard parameters for Vehicle {sysid}", "#", f"# Stack: {stack}", f"# Vehicle: {vehicle}",
             f"# Version: {_version()}", "#", f"# {COLUMNS}"]
    for r in sorted(rows, key=lambda r: (r.compid, r.name)):
        lines.append(f"{r.sysid}\t{r.compid}\t{r.name}\t{format_value(r.value, r.type)}\t{r.type}")
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        raise ParamsFileError(f"cannot write {path}: {exc.strerror or exc}") from None


def read_params_file(path: Path | str) -> list[ParamRow]:
    """Parse a .params file; ParamsFileError naming the line for anything malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ParamsFileError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise ParamsFileError(f"{path}: not a text file") from None
    except OSError as exc:
        raise ParamsFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    rows: list[ParamRow] = []
    first_line: dict[tuple[int, str], int] = {}
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        where = f"{path}:{n}"
        parts = line.rstrip("\r\n").split("\t") if "\t" in line else s.split()
        parts = [p.strip() for p in parts]
        if len(parts) != 5:
            raise ParamsFileError(f"{where}: expected 5 tab-separated fields ({COLUMNS}), found {len(parts)}")
        vid_s, cid_s, name, value_s, type_s = parts
        vid = _int_field(where, "Vehicle-Id", vid_s, 1, 255)
        cid = _int_field(where, "Component-Id", cid_s, 0, 255)
        if not name or len(name) > 16 or not name.isascii() or not name.isprintable():
            raise ParamsFileError(f"{where}: parameter name {name!r} is not 1..16 printable ASCII characters")
        ptype = _int_field(where, "Type", type_s, 1, 10)
        if ptype not in INT_TYPES and ptype != REAL32:
            raise ParamsFileError(f"{where}: {name}: type {ptype} is not supported (6 INT32, 9 REAL32)")
        value = _value_field(where, name, value_s, ptype)
        key = (cid, name)
        if key in first_line:
            raise ParamsFileError(f"{where}: {name} appears again (first on line {first_line[key]})")
        first_line[key] = n
        rows.append(ParamRow(vid, cid, name, value, ptype, n))
    return rows


def _int_field(where: str, what: str, text: str, lo: int, hi: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise ParamsFileError(f"{where}: {what} {text!r} is not an integer") from None
    if not lo <= v <= hi:
        raise ParamsFileError(f"{where}: {what} {v} outside {lo}..{hi}")
    return v


def _value_field(where: str, name: str, text: str, ptype: int) -> float | int:
    try:
        f = float(text)
    except ValueError:
        raise ParamsFileError(f"{where}: {name}: value {text!r} is not a number") from None
    if not math.isfinite(f):
        raise ParamsFileError(f"{where}: {name}: value {text!r} is not a finite number")
    if ptype in INT_TYPES:
        try:
            return int(text)
        except ValueError:
            if not f.is_integer():
                raise ParamsFileError(f"{where}: {name}: value {text!r} is not an integer (type {ptype})") from None
            return int(f)
    return f


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("sfly-hil")
    except Exception:
        return "unknown"


# --------------------------------------------------------------------------- a parameter client
class ParamClient:
    """The ground-station side of the parameter protocol over one MavEndpoint.

    target_sysid None: lock onto the first vehicle that answers. Every wait is bounded by
    the timeouts given; `clock` is the wall clock (the peer is a live vehicle)."""

    def __init__(self, ep, target_sysid: int | None = None, target_compid: int | None = mavlink.MAV_COMP_ID_AUTOPILOT1,
                 clock: Callable[[], float] = time.monotonic):
        self.ep = ep
        self.target_sysid = target_sysid
        self.target_compid = target_compid
        self.clock = clock

    def _from_target(self, msg) -> bool:
        if self.target_sysid is not None and msg.get_srcSystem() != self.target_sysid:
            return False
        if self.target_compid is not None and msg.get_srcComponent() != self.target_compid:
            return False
        return True

    def _lock(self, msg) -> None:
        if self.target_sysid is None:
            self.target_sysid = msg.get_srcSystem()
        if self.target_compid is None:
            self.target_compid = msg.get_srcComponent()

    def _targets(self) -> tuple[int, int]:
        return self.target_sysid or 0, self.target_compid or 0

    def _messages(self, until_s: float):
        """Messages that arrive before until_s (waits at most 50 ms at a time)."""
        remaining = until_s - self.clock()
        if remaining > 0:
            self.ep.wait(min(0.05, remaining))
        return self.ep.receive()

    def fetch_all(self, timeout_s: float = 10.0) -> list[ParamRow]:
        """Every parameter of the target, in index order; SflyError (one line) on failure."""
        from autopilot.param_service import decode_param_value

        ep, mav = self.ep, self.ep.mav
        start = self.clock()
        deadline = start + timeout_s
        got: dict[int, ParamRow] = {}
        count: int | None = None
        tries: dict[int, int] = {}
        ep.send(mav.param_request_list_encode(*self._targets()))
        last_rx = last_list = start
        while count is None or len(got) < count:
            now = self.clock()
            if now >= deadline:
                if count is None:
                    who = f"vehicle {self.target_sysid}" if self.target_sysid else "any vehicle"
                    raise SflyError(f"no answer to PARAM_REQUEST_LIST from {who} on {ep.link.url} "
                                    f"within {timeout_s:g} s")
                raise SflyError(f"vehicle {self.target_sysid}: {len(got)} of {count} parameters after {timeout_s:g} s")
            for msg in self._messages(deadline):
                if msg.get_type() != "PARAM_VALUE" or not self._from_target(msg):
                    continue
                if msg.param_index == 65535 or msg.param_count == 0:      # PX4's _HASH_CHECK
                    continue
                self._lock(msg)
                if count is None:
                    count = msg.param_count
                if msg.param_index >= count:
                    continue
                try:
                    value = decode_param_value(msg.param_value, msg.param_type)
                except SflyError:
                    log.warning("vehicle %d: %s has unsupported type %d", self.target_sysid, msg.param_id, msg.param_type)
                    continue
                got[msg.param_index] = ParamRow(msg.get_srcSystem(), msg.get_srcComponent(), msg.param_id,
                                                value, msg.param_type)
                last_rx = self.clock()
            now = self.clock()
            if count is None:
                if now - last_list >= LIST_RETRY_S:
                    ep.send(mav.param_request_list_encode(*self._targets()))
                    last_list = now
            elif len(got) < count and now - last_rx >= GAP_S:
                missing = [i for i in range(count) if i not in got][:READ_BATCH]
                for i in missing:
                    tries[i] = tries.get(i, 0) + 1
                    if tries[i] > READ_TRIES:
                        raise SflyError(f"vehicle {self.target_sysid}: parameter index {i} of {count} "
                                        f"not received after {READ_TRIES} requests")
                    ep.send(mav.param_request_read_encode(self.target_sysid, self.target_compid, b"", i))
                log.debug("requested %d missing parameters by index", len(missing))
                last_rx = now
        log.info("vehicle %d: %d parameters in %.2f s", self.target_sysid, count, self.clock() - start)
        return [got[i] for i in range(count)]

    def set(self, name: str, value: float | int, param_type: int, *, timeout_s: float = 0.5,
            tries: int = 3) -> tuple[bool, float | int | None, str]:
        """PARAM_SET and wait for the echo: (accepted, value in force or None, reason if not)."""
        from autopilot.param_service import decode_param_value, encode_param_value, error_name

        ep = self.ep
        try:
            raw = encode_param_value(value, param_type)
        except SflyError as exc:
            return False, None, str(exc)
        sysid, compid = self._targets()
        echo: float | int | None = None
        error: int | None = None
        for _ in range(max(1, tries)):
            ep.send(ep.mav.param_set_encode(sysid, compid, name.encode("ascii"), raw, param_type))
            until = self.clock() + timeout_s
            while self.clock() < until:
                for msg in self._messages(until):
                    kind = msg.get_type()
                    if not self._from_target(msg) or kind not in ("PARAM_VALUE", "PARAM_ERROR"):
                        continue
                    if msg.param_id != name:
                        continue
                    if kind == "PARAM_ERROR":
                        error = msg.error
                        if error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST:
                            return False, None, "the vehicle has no such parameter"
                        continue
                    try:
                        echo = decode_param_value(msg.param_value, msg.param_type)
                    except SflyError:
                        continue
                    if _same(value, echo, param_type):
                        return True, echo, ""
                    if error is not None:
                        return False, echo, f"{error_name(error)}, value in force {_show(echo)}"
            if error is not None:
                return False, echo, error_name(error)
        if echo is not None:
            return False, echo, f"value in force {_show(echo)}"
        return False, None, f"no answer within {max(1, tries)} x {timeout_s:g} s"


def _same(sent: float | int, echo: float | int, ptype: int) -> bool:
    if ptype in INT_TYPES:
        return int(sent) == int(echo)
    f32 = lambda x: struct.unpack("<f", struct.pack("<f", x))[0]     # noqa: E731
    try:
        return f32(float(sent)) == f32(float(echo)) or math.isclose(sent, echo, rel_tol=1e-6, abs_tol=1e-9)
    except OverflowError:
        return False


def _show(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


# --------------------------------------------------------------------------- commands
def _open_client(args):
    from common.links import open_link
    from common.mavlink_io import MavEndpoint

    link = open_link(args.link)
    ep = MavEndpoint(link, sysid=CLIENT_SYSID, compid=CLIENT_COMPID)
    return ep, ParamClient(ep, args.sysid, args.compid)


def cmd_export(args) -> int:
    path = Path(args.file)
    if args.state:
        store = _state_store(args.state, must_exist=True)
        sysid = int(store.get("MAV_SYS_ID")) if "MAV_SYS_ID" in store else 1
        rows = [ParamRow(sysid, args.compid or 1, d.name, store.get(d.name), d.type) for d in store]
        write_params_file(path, rows, sysid=sysid)
        print(f"wrote {len(rows)} parameters of {args.state} to {path}")
        return 0
    ep, client = _open_client(args)
    try:
        rows = client.fetch_all(timeout_s=args.timeout if args.timeout is not None else 10.0)
    finally:
        ep.close()
    write_params_file(path, rows, sysid=client.target_sysid)
    print(f"wrote {len(rows)} parameters of vehicle {client.target_sysid} to {path}")
    return 0


def cmd_import(args) -> int:
    rows = read_params_file(args.file)
    refused: list[tuple[ParamRow, str]] = []
    if args.state:
        store = _state_store(args.state, must_exist=False)
        from autopilot.params import ParamError
        changed = 0
        for r in rows:
            try:
                store.set(r.name, r.value, persist=False)
                changed += 1
            except ParamError as exc:
                refused.append((r, str(exc)))
        if changed:
            store.persist()
        where = str(args.state)
    else:
        vids = sorted({r.sysid for r in rows})
        if args.sysid is None and len(vids) > 1:
            raise ParamsFileError(f"{args.file} holds parameters of vehicles {vids}: choose one with --sysid")
        sysid = args.sysid if args.sysid is not None else (vids[0] if vids else 1)
        ep, client = _open_client(argparse.Namespace(link=args.link, sysid=sysid, compid=None))
        timeout = args.timeout if args.timeout is not None else 0.5
        try:
            for r in rows:
                client.target_compid = r.compid
                ok, _, why = client.set(r.name, r.value, r.type, timeout_s=timeout)
                if not ok:
                    refused.append((r, f"{r.name}: {why}"))
        finally:
            ep.close()
        changed = len(rows) - len(refused)
        where = f"vehicle {sysid}"
    for r, why in refused:
        print(f"sfly params: {args.file}:{r.line}: refused: {why}", file=sys.stderr)
    print(f"set {changed} of {len(rows)} parameters on {where}" + (f", {len(refused)} refused" if refused else ""))
    return 1 if refused else 0


def _state_store(state: str, *, must_exist: bool):
    from autopilot.params import DEFINITIONS, ParamStore
    path = Path(state)
    if must_exist and not path.exists():
        raise ParamsFileError(f"{path}: no such parameter state file")
    return ParamStore(DEFINITIONS, path)


def build_parser(p: argparse.ArgumentParser | None = None, *, standalone: bool = True) -> argparse.ArgumentParser:
    """The `params` arguments, on `p` (a subparser of `sfly`) or on a new parser."""
    if p is None:
        p = argparse.ArgumentParser(prog="sfly params", description="export/import vehicle parameters "
                                    "as a QGroundControl .params file")
    if standalone:
        p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="params_command", required=True)
    for name, func, helptext in (("export", cmd_export, "write a vehicle's parameters to FILE"),
                                 ("import", cmd_import, "set a vehicle's parameters from FILE")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("file", metavar="FILE", help="QGroundControl .params file")
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument("--link", metavar="URL", help="live vehicle link, e.g. udpin:0.0.0.0:14550")
        src.add_argument("--state", metavar="PATH", help="a vehicle's persisted parameter file (offline)")
        s.add_argument("--sysid", type=int, help="target vehicle (default: first to answer / the file's)")
        if name == "export":
            s.add_argument("--compid", type=int, default=mavlink.MAV_COMP_ID_AUTOPILOT1,
                           help="target component (default 1; import uses the file's Component-Id)")
        s.add_argument("--timeout", type=float, help="export: overall s (10); import: s per echo (0.5)")
        s.set_defaults(params_func=func)
    return p


def register(subparsers) -> argparse.ArgumentParser:
    """Add `params` to sfly's subparsers (tools/cli.py): sfly's own -v and error handling apply."""
    p = subparsers.add_parser("params", help="export/import parameters as a QGroundControl .params file")
    build_parser(p, standalone=False)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if args.sysid is not None and not 1 <= args.sysid <= 255:
        raise SflyError(f"--sysid {args.sysid} is outside 1..255")
    return args.params_func(args)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    if not logging.getLogger().handlers:
        level = logging.WARNING - 10 * args.verbose
        logging.basicConfig(level=max(logging.DEBUG, level), format="%(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except SflyError as exc:
        print(f"sfly params {args.params_command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
