"""Serial port listing for ``gyromag ports``."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PortEntry:
    """One serial port the OS reports."""

    device: str  #: path to pass to --port
    description: str
    hwid: str


def list_ports() -> list[PortEntry]:
    """The serial ports pyserial finds (USB adapters, built-in UARTs), sorted by device path."""
    from serial.tools import list_ports as lp

    return sorted((PortEntry(p.device, p.description or "", p.hwid or "") for p in lp.comports()),
                  key=lambda e: e.device)


def format_ports(entries: list[PortEntry]) -> str:
    """Text for the terminal: one port per line, or a hint when there is none."""
    if not entries:
        return ("no serial ports found (plug the receiver in; for the synthetic device run "
                "`gyromag simulate` and use the port path it prints)")
    w = max(len(e.device) for e in entries)
    return "\n".join(f"{e.device:<{w}}  {e.description}  [{e.hwid}]" for e in entries)
