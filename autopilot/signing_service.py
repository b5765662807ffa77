"""The signing micro-service: SETUP_SIGNING sets (or clears) this vehicle's MAVLink 2
secret key on the link it arrived on and persists it in the KeyStore, and
``attach()`` turns signing on for a vehicle link from the stored key at start-up.

Security (spec, "Secret Key Management"): SETUP_SIGNING should only ever be sent
over a secure link (USB, a wired or in-process connection) and never be
forwarded. This emulated FCU cannot tell a secure link from an insecure one, so:

  * while the vehicle has no key (none stored, and this link is not signing), a
    SETUP_SIGNING is accepted on any link, signed or not: trust on first use.
    Whoever reaches the link first can set the key, so provision over a secure
    link, or beforehand with ``sfly keys``, before the vehicle goes on a radio or
    network link;
  * once the vehicle has a key, a SETUP_SIGNING is accepted only if it arrived
    correctly signed with the current key (``msg.get_signed()``: verified by the
    endpoint), on a link that is signing. Unsigned ones are already dropped by the
    endpoint (SETUP_SIGNING can never be in accept_unsigned); the check here also
    refuses it on a vehicle link that was left unsigned while a key is stored, so
    that link cannot replace the key that protects the others;
  * an all-zero key with initial_timestamp 0 disables signing (spec), under the
    same rule, so only a holder of the current key can turn it off; an all-zero
    key with another timestamp is refused (it is no secret);
  * a key is used only once it is stored (a storage error refuses the message),
    and a key file that cannot be read counts as a key (fail closed);
  * SETUP_SIGNING is consumed here (handle() returns True for every one, whatever
    its target) and never forwarded: this FCU routes nothing.

The reply is a STATUSTEXT on the same link ("Signing: key set" / "Signing:
disabled" / "Signing: SETUP_SIGNING refused ..."), sent after the change, so it is
already signed with the new key; QGroundControl waits for a HEARTBEAT or such a
STATUSTEXT after its SETUP_SIGNING. The spec defines no acknowledgement.

The new key applies to the link the message arrived on; the vehicle's other links
keep theirs until they are attached again (PX4 likewise re-reads its key file per
MAVLink instance). The local timestamp becomes max(current, initial_timestamp,
wall clock).
"""
from __future__ import annotations

import logging
import time
import weakref
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import development as mavlink

from common.errors import SflyError
from common.signing import DEFAULT_ACCEPT_UNSIGNED, KEY_LEN, KeyStore, SigningConfig, check_sysid, fingerprint

if TYPE_CHECKING:
    from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)

_BLANK = bytes(KEY_LEN)


class SigningService:
    """VehicleService for SETUP_SIGNING (see the module docstring for the rules)."""

    def __init__(self, store: KeyStore, *, sysid: int, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
                 accept_unsigned: frozenset[str] = DEFAULT_ACCEPT_UNSIGNED,
                 unix_time_s: Callable[[], float] = time.time) -> None:
        self.store = store
        self.sysid = check_sysid(sysid)
        self.compid = compid
        self.accept_unsigned = frozenset(accept_unsigned)
        self.unix_time_s = unix_time_s
        self._link_ids: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()   # endpoint -> link_id
        self.keys_set = 0
        self.disabled = 0
        self.refused = 0

    # ------------------------------------------------------------------ links
    def link_id_for(self, ep: "MavEndpoint") -> int:
        """The link_id this vehicle signs with on ep: given to attach(), else the next free one."""
        lid = self._link_ids.get(ep)
        if lid is None:
            used = set(self._link_ids.values())
            lid = next(i for i in range(256) if i not in used)
            self._link_ids[ep] = lid
        return lid

    def attach(self, ep: "MavEndpoint", link_id: int | None = None) -> bool:
        """Register a vehicle link and turn signing on for it if the vehicle has a stored
        key; True when it now signs. Call once per vehicle link at start-up."""
        if link_id is not None:
            if not 0 <= link_id <= 255:
                raise ValueError(f"signing link_id {link_id} is outside 0..255")
            self._link_ids[ep] = link_id
        key = self.store.load(self.sysid)
        if key is None:
            return False
        ep.enable_signing(self._config(key, self.link_id_for(ep)), unix_time_s=self.unix_time_s)
        log.info("vehicle %d: signing on %s (key sha256:%s, link_id %d)", self.sysid, ep.link.url,
                 fingerprint(key)[:16], self.link_id_for(ep))
        return True

    def _config(self, key: bytes, link_id: int) -> SigningConfig:
        return SigningConfig(secret_key=key, link_id=link_id, accept_unsigned=self.accept_unsigned)

    # ------------------------------------------------------------------ VehicleService
    def handle(self, ep: "MavEndpoint", msg) -> bool:
        if msg.get_type() != "SETUP_SIGNING":
            return False
        if msg.target_system != self.sysid or msg.target_component not in (0, self.compid):
            return True                             # not for us; consumed, never forwarded
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        has_key = ep.signing is not None or self._stored_key_or_unreadable()
        if has_key and not msg.get_signed():
            return self._refuse(ep, "SETUP_SIGNING refused: not signed", "not signed with the current key")
        if len(key) != KEY_LEN:
            return self._refuse(ep, "SETUP_SIGNING refused: bad key", f"key of {len(key)} bytes")
        if key == _BLANK:
            if ts != 0:
                return self._refuse(ep, "SETUP_SIGNING refused: zero key", "all-zero key, non-zero timestamp")
            if not has_key:
                return True                         # already off: nothing to do (as PX4)
            try:
                self.store.clear(self.sysid)
            except SflyError as exc:
                return self._refuse(ep, "SETUP_SIGNING refused: storage error", str(exc))
            ep.enable_signing(None)
            self.disabled += 1
            log.warning("vehicle %d: signing disabled by SETUP_SIGNING on %s", self.sysid, ep.link.url)
            self._reply(ep, mavlink.MAV_SEVERITY_NOTICE, "Signing: disabled")
            return True
        try:
            self.store.save(self.sysid, key)          # first: a key that is not kept is not used (as PX4)
        except SflyError as exc:
            return self._refuse(ep, "SETUP_SIGNING refused: storage error", str(exc))
        ep.enable_signing(self._config(key, self.link_id_for(ep)), initial_timestamp=ts,
                          unix_time_s=self.unix_time_s)
        self.keys_set += 1
        log.warning("vehicle %d: signing key set by SETUP_SIGNING on %s (sha256:%s)", self.sysid,
                    ep.link.url, fingerprint(key)[:16])
        self._reply(ep, mavlink.MAV_SEVERITY_NOTICE, "Signing: key set")
        return True

    def service(self, t_us: int) -> None:
        """Nothing periodic: the local timestamp follows the wall clock by itself."""

    # ------------------------------------------------------------------ helpers
    def _stored_key_or_unreadable(self) -> bool:
        try:
            return self.store.load(self.sysid) is not None
        except SflyError as exc:                    # fail closed: an unreadable key may exist
            log.warning("vehicle %d: %s", self.sysid, exc)
            return True

    def _refuse(self, ep: "MavEndpoint", text: str, why: str) -> bool:
        self.refused += 1
        log.warning("vehicle %d: SETUP_SIGNING on %s refused: %s", self.sysid, ep.link.url, why)
        self._reply(ep, mavlink.MAV_SEVERITY_WARNING, text)
        return True

    @staticmethod
    def _reply(ep: "MavEndpoint", severity: int, text: str) -> None:
        ep.send(ep.mav.statustext_encode(severity, text.encode()[:50]))
