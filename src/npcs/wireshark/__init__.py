"""A Wireshark dissector for npcs's datagrams, and capturing a run's packets.

``npcs wireshark --path`` prints where the Lua dissector is (``npcs.lua`` in this package);
``tshark -X lua_script:PATH -r run.pcap`` then decodes every field of the protocol
(docs/protocol.md, versions 2 and 3; a version-3 payload is shown as ciphertext, since
decrypting it needs the key) and flags malformed datagrams with the codec's reasons. :mod:`.capture` records a run's packets
(``npcs realtime --pcap FILE``, ``npcs testbed run --pcap FILE``). See docs/wireshark.md.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["dissector_path"]


def dissector_path() -> Path:
    """The Lua dissector shipped with the package."""
    return Path(__file__).with_name("npcs.lua")
