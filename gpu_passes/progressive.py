"""When a progressive bake (``bake_until`` NOISE or TIME) traces another round, and how
many photons: pure functions of what the rounds so far measured, so the rules are tested
without a clock.

NOISE: a small pilot (``NOISE_PILOT``: a target the pilot already meets costs no more
than the pilot), then noise ~ photons^-1/2 at a fixed kernel gives the photons for the
target from that one measurement (``noise.photons_for_noise``). The next round aims 20 %
past the prediction: the estimate scatters by ~4 % (one sigma, measured on the closed
sphere: neighbouring texels share photons, so fewer independent samples than texels),
which is ~8 % in photons, so the margin is over two sigma and a third round is rare. A
round adds at least a quarter of the photons so far, so none is a sliver. It stops at the
target, at the photon cap (``photons``), or after ``MAX_ROUNDS``.

TIME: a pilot of one chunk per tracing process (``time_pilot``), so its photons per
second are those of every core at work, then that rate times what is left of the budget once
the final gather (as long as the last one) and the write are reserved, times 0.95 (small
rounds pay for starting the workers, so large ones run a little faster: aim just under
the budget). A round that would add less than a quarter of the photons so far (noise
-11 %) is not worth its gather and is not started.
"""
from . import noise as _noise

NOISE_PILOT = 1 << 15  # the first round of a NOISE bake (half a chunk: one process)
MAX_ROUNDS = 6
MIN_ROUND_PHOTONS = 1 << 14
NOISE_MARGIN = 1.2
MIN_GROWTH = 1.25
TIME_SAFETY = 0.95


def time_pilot(processes, chunk):
    """The first round of a TIME bake: one chunk of ``chunk`` photons per process."""
    return max(1, int(processes)) * int(chunk)


def first_round(mode, cap, processes=1, chunk=1 << 16):
    """Photons of the first round: all of them for PHOTONS, the pilot otherwise."""
    if mode == "PHOTONS":
        return int(cap)
    pilot = NOISE_PILOT if mode == "NOISE" else time_pilot(processes, chunk)
    return min(int(cap), pilot)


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
