"""ncic: noncontact impedance control for redundant manipulators (Tsuji, Kaneko et al., 1999)."""

__version__ = "0.1.0"
