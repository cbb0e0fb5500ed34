"""The virtual session's presets: how finely the virtual scanner samples and how many held-out poses it makes.

A light module (no numpy) so the command line lists the presets without importing the virtual subject.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """How a session is scanned: pitch (metres), dot size and the number of held-out poses."""

    name: str
    pitch_horizontal: float
    pitch_vertical: float
    dot_radius: float
    heldout: int


PRESETS = {
    "paper": Preset("paper", 0.005, 0.002, 0.005, 30),  # the Cyberware WB4 of §2.1
    # Coarser pitch so the whole demo runs in minutes; dots grow so each still spans several samples.
    "quick": Preset("quick", 0.006, 0.0025, 0.006, 12),
}
DEFAULT_PRESET = "quick"
"""The preset of ``posable synth`` and the demo when none is named."""

FRAMES = ("posable", "studio")
"""How ``posable synth --export`` writes the scans and labels: in posable's frame (metres, Y up, facing +Z), or as
a studio's scanner would (``pipeline.synth.session.studio_transform``: textured OBJ scans on a turntable,
:mod:`pipeline.synth.textured`). The truth stays in posable's frame."""
