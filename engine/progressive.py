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

``merge_flux`` / ``merge_trace`` combine the rounds into one photon map and one account.
"""
import dataclasses

import numpy as np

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


# ----------------------------------------------------------------- combining the rounds
# Rounds draw independent photon streams; each round's maps are normalised to its own
# photon count, so N photons in rounds are the same estimate as N photons at once when
# they are combined photon-weighted.

def merge_flux(old, new, before, n):
    """One image's maps after a round: ``old`` = (flux, flux_a, flux_sq) of the ``before``
    photons so far, ``new`` the same of the round's ``n`` photons. Each photon's flux is
    scaled by n / after, its square by that squared; flux_a stays float32."""
    (flux, flux_a, flux_sq), (r_flux, r_flux_a, r_flux_sq) = old, new
    if before == 0:
        return r_flux, r_flux_a, r_flux_sq
    after = before + n
    return ((flux * before + r_flux * n) / after,
            ((flux_a.astype(np.float64) * before + r_flux_a * n) / after).astype(np.float32),
            flux_sq * (before / after) ** 2 + r_flux_sq * (n / after) ** 2)


def merge_trace(previous, result, maps):
    """One account (TraceResult) of all rounds: counts and seconds add up, the energy
    account per bounce is photon-weighted like the maps, and ``maps`` = (flux, flux_a,
    flux_sq), each a list per image, are the combined maps (``merge_flux``)."""
    if previous is None:
        return result
    before, n = previous.photons_emitted, result.photons_emitted
    after = before + n
    flux, flux_a, flux_sq = maps
    return dataclasses.replace(
        result, photons_emitted=after, rays_cast=previous.rays_cast + result.rays_cast,
        deposits=previous.deposits + result.deposits,
        seconds=previous.seconds + result.seconds,
        chunk_seconds=previous.chunk_seconds + result.chunk_seconds,
        cast_seconds=previous.cast_seconds + result.cast_seconds,
        photons_a=previous.photons_a + result.photons_a,
        # Watts of the whole emission in each round, like the maps: photon-weighted.
        deposited_by_bounce=(previous.deposited_by_bounce * before
                             + result.deposited_by_bounce * n) / after,
        reflected_by_bounce=(previous.reflected_by_bounce * before
                             + result.reflected_by_bounce * n) / after,
        flux=list(flux), flux_a=list(flux_a), flux_sq=list(flux_sq))


def time_reserve(gather_seconds, read_seconds, images):
    """Seconds a TIME bake keeps for its end: a final gather as long as the last one,
    reading the scene again's worth of slack, and ~20 ms per image to write."""
    return gather_seconds + read_seconds + 0.02 * images
