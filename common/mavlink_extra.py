"""Messages of the MAVLink standard that pymavlink's generated dialects lack.

PROTOCOL_VERSION (#300, minimal.xml of the spec) is missing from pymavlink 2.4's
dialects; it is written here in the generated classes' own shape (same base
class, packing and CRC-extra handling), not by editing generated code.
"""
from __future__ import annotations

import struct

from pymavlink.dialects.v20 import development as mavlink

MAVLINK_MSG_ID_PROTOCOL_VERSION = 300


class MAVLink_protocol_version_message(mavlink.MAVLink_message):
    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    crc_extra = 217                       # mavlink_msg_protocol_version.h
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int, spec_version_hash, library_version_hash):
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra,
                          self.unpacker.pack(self.version, self.min_version, self.max_version,
                                             *self.spec_version_hash, *self.library_version_hash),
                          force_mavlink1=force_mavlink1)
