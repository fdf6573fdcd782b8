"""One DBC message's plain little-endian integer signals packed into its bytes and read back.

:class:`SignalPacking` reads each signal's start bit, length and sign off the cantools
message, so the DBC stays the source of truth. The codec (:mod:`.codec`) packs and reads
every frame of every node through it, and the MCAP writer decodes every frame it logs
through it. It imports cantools' types and nothing of the scenario or numpy: the log
writer's process and python-can's plugin loading stay light.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from cantools.database.can import Message

__all__ = ["SignalField", "SignalPacking"]


class SignalField(NamedTuple):
    """Where one integer signal sits in a frame read as one little-endian integer."""

    name: str  # the key of pack() and unpack()
    shift: int  # start bit
    mask: int  # (1 << length) - 1
    sign: int  # the sign bit's value (1 << (length - 1)), or 0 for an unsigned signal
    span: int  # 1 << length, subtracted from a negative value


class SignalPacking:
    """Where one message's integer signals sit in its bytes, read off the cantools Message.

    Written by hand because cantools' encode and decode are general (scaling,
    choices, multiplexing, containers, big-endian bit numbering) and cost
    several microseconds a frame, on the path every frame of every node takes.
    Plain little-endian integer signals pack as shifts of one little-endian
    integer; the layout comes from the same cantools Message, so the DBC stays
    the source of truth, and tests hold both byte for byte equal to cantools.

    :meth:`pack` and :meth:`unpack` are compiled per message when it is read (one
    expression each, the signals' shifts and masks as constants): a loop over the
    fields cost twice as much, and every frame sent or received takes one of them.
    """

    __slots__ = ("fields", "length", "pack", "unpack")

    #: raw values by key -> the frame's bytes
    pack: Callable[[Mapping[str, Any]], bytes]
    #: a frame's bytes (at least :attr:`length` of them) -> raw values by key, in signal order
    unpack: Callable[[bytes], dict[str, int]]

    def __init__(self, message: Message, short: Mapping[str, str] | None = None) -> None:
        """``short`` maps signal names to the keys of :meth:`pack` and :meth:`unpack`
        (default: the signal names themselves)."""
        short = short if short is not None else {sig.name: sig.name for sig in message.signals}
        self.length: int = message.length
        #: one :class:`SignalField` per signal
        self.fields: tuple[SignalField, ...] = tuple(
            SignalField(short[sig.name], sig.start, (1 << sig.length) - 1,
                        (1 << (sig.length - 1)) if sig.is_signed else 0, 1 << sig.length)
            for sig in message.signals
        )
        self.pack, self.unpack = _compile_packing(self.fields, self.length)

    @staticmethod
    def fits(message: Message) -> bool:
        return (
            not message.is_multiplexed()
            and not message.is_container
            and all(sig.byte_order == "little_endian" and not sig.is_float
                    and sig.start + sig.length <= 8 * message.length
                    for sig in message.signals)
        )


def _compile_packing(
    fields: tuple[SignalField, ...], length: int
) -> tuple[Callable[[Mapping[str, Any]], bytes], Callable[[bytes], dict[str, int]]]:
    """pack() and unpack() of one layout, as straight-line code (see :class:`SignalPacking`).

    pack: ``(values[name] & mask) << shift`` OR-ed over the fields, as little-endian bytes;
    unpack: each field ``(raw >> shift) & mask``, and a signed one sign-extended as
    ``(value ^ sign) - sign`` (equal to ``value - span`` when the sign bit is set).
    """
    terms = [f"((values[{name!r}] & {mask}) << {shift})"
             for name, shift, mask, _, _ in fields]
    items = []
    for name, shift, mask, sign, _ in fields:
        value = f"((raw >> {shift}) & {mask})" if shift else f"(raw & {mask})"
        items.append(f"{name!r}: (({value} ^ {sign}) - {sign})" if sign else f"{name!r}: {value}")
    source = (
        f"def pack(values):\n    return ({' | '.join(terms) or '0'}).to_bytes({length}, 'little')\n"
        f"def unpack(data):\n    raw = _from_bytes(data[:{length}], 'little')\n"
        f"    return {{{', '.join(items)}}}\n"
    )
    namespace: dict[str, Any] = {"_from_bytes": int.from_bytes}
    exec(compile(source, "<SignalPacking>", "exec"), namespace)  # source built above only
    return namespace["pack"], namespace["unpack"]
