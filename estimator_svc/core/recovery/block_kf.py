"""xi as a parameter of a linear regression, solved by a two-state Kalman filter over blocks.

The injection acts like a differentiator of the sliding output's noise, so its time
integral I(t) = int f3_hat dt carries white noise instead of differentiated noise. With
Psi(t) = int phi dt::

    I = T + noise,    T_j = T_{j-1} + xi (Psi_j - Psi_{j-1}),    state [T, xi]

updated once per block of ``block_steps`` observer steps with the block means of I and
Psi. When the block is not observable the filter still tracks T but its gain on xi is zero:
xi is held, and its variance grows at ``xi_unobserved_walk_per_sqrt_s`` because the road
may change unseen. The measurement noise adapts to the gated innovations (Mehra).

The filter is computed by `_observer_kernel.recovery_step` and `block_update`.
"""

from __future__ import annotations

R_ADAPT_TIME_S = 1.0
"""Time constant of the adaptive measurement-noise estimate [s]."""

INNOVATION_GATE = 3.0
"""Normalised innovations above this do not adapt the noise estimate [std]."""
