"""When a progressive bake (``bake_until`` NOISE or TIME) traces another round, and how
many photons: pure functions of what the rounds so far measured, so the rules are tested
without a clock.

NOISE: noise ~ photons^-1/2 at a fixed kernel, so the photons for the target follow from
one measurement (``noise.photons_for_noise``); the next round aims 10 % past that
prediction (the estimate itself is good to about +-2 %) and adds at least a quarter of the
photons so far, so no round is a sliver. It stops at the target, at the photon cap
(``photons``), or after ``MAX_ROUNDS``.

TIME: the photons per second of the rounds so far times what is left of the budget once
the final gather (as long as the last one) and the write are reserved, times 0.95 (small
rounds pay for starting the workers, so large ones run a little faster: aim just under
the budget). A round that would add less than a quarter of the photons so far (noise
-11 %) is not worth its gather and is not started.
"""
from . import noise as _noise

PILOT_PHOTONS = 1 << 17  # the first round of a progressive bake: 2 chunks, one per core
MAX_ROUNDS = 6
MIN_ROUND_PHOTONS = 1 << 14
NOISE_MARGIN = 1.1
MIN_GROWTH = 1.25
TIME_SAFETY = 0.95


def first_round(mode, cap):
    """Photons of the first round: all of them for PHOTONS, the pilot otherwise."""
    return int(cap) if mode == "PHOTONS" else min(int(cap), PILOT_PHOTONS)


def next_noise_round(done, cap, noise, target, rounds):
    """Photons for the next NOISE round (0 = stop) and why it stops ('' while going on,
    'target', 'cap', 'rounds' or 'unmeasured')."""
    if noise is None:
        return 0, "unmeasured"
    if noise <= target:
        return 0, "target"
    if done >= cap:
        return 0, "cap"
    if rounds >= MAX_ROUNDS:
        return 0, "rounds"
    want = max(int(_noise.photons_for_noise(done, noise, target) * NOISE_MARGIN),
               int(done * MIN_GROWTH))
    return min(int(cap), want) - int(done), ""


def next_time_round(done, cap, budget, elapsed, trace_seconds, reserve, rounds):
    """Photons for the next TIME round (0 = stop). ``elapsed``: seconds since the bake
    began; ``trace_seconds``: seconds spent tracing the ``done`` photons; ``reserve``:
    seconds kept for the final gather and the write."""
    if done >= cap or rounds >= MAX_ROUNDS:
        return 0
    rate = done / max(float(trace_seconds), 1e-6)
    left = float(budget) - float(elapsed) - float(reserve)
    photons = min(int(rate * left * TIME_SAFETY), int(cap) - int(done))
    return photons if photons >= max(MIN_ROUND_PHOTONS, int(done) // 4) else 0
