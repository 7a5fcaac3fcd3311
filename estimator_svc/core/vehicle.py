"""The vehicle around the estimated corners: corner names."""

from __future__ import annotations

CORNERS = ("FL", "FR", "RL", "RR")
"""Corner names, in the order of their codes in the estimate frame (front left = 0)."""
