"""The electrosensory electronics chain (paper Fig. 2, sections III-A and VI-A).

The differential perturbation dphi(a) - dphi(b) arrives as a 1 kHz square wave
in phase with the drive. The chain is:

1. differential amplifier of gain G; its output saturates at the rails (+/-10 V);
2. analog switch driven by the drive square wave, passing the amplified signal
   or its negative (synchronous detection, a matched filter);
3. first-order RC low-pass of time constant tau, whose output is the reading.

Noise grows with gain as section VI-A describes: an input-referred noise
sigma_in, amplified by G, plus noise sigma_out from the stages downstream.
Both are given as the rms of one time-averaged reading; one reading's noise
is sqrt((G sigma_in)^2 + sigma_out^2).

Two modes, which agree (tests/twin/test_electronics.py):

* ``closed form`` (default): a square wave times its own reference is a constant,
  and clipping a square wave clips its amplitude, so the settled low-pass output
  is clip(G s). One reading is clip(G s + noise, -rail, +rail).
* ``samples``: the waveform simulated at ``sample_rate_hz`` through amplifier,
  rails, switch and a discrete RC filter (scipy.signal.lfilter) over the
  measurement window of 7 tau, starting from a discharged filter (settled to
  1 - e^-7, 0.09 %). Its white noise per sample is scaled so that the filtered
  output has the same rms as the closed form. The per-sample noise is then
  ~63x the per-reading noise (200 kHz into a 10 ms filter), and the rails clip
  it sample by sample: the two modes agree only while gain x input noise x 63
  stays well inside the rail. They agree within 1 % in every built-in scene but
  the two small-sphere marine ones (gain 6e5: 11 V rms a sample), where a 2.0 V
  signal reads about 1.24 V sample by sample (a clipped Gaussian's mean). The backends use
  the closed form.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from electrolocation.models.scene import Amplifier

# A gain step (gain switching, paper VII): the gain stage switches and recovers first (a
# small-signal relay's operate time or a programmable-gain amplifier's overload recovery;
# datasheet figures 0.01-5 ms), then the RC low-pass moves from the old settled level to the new
# one, e^(-t/tau): within 0.09 % after 7 tau, the settling a reading's window allows.
GAIN_SWITCH_S = 1e-3
SATURATION_TOL_V = 1e-9        # a reading this close to a rail counts as saturated (rounding)


class Electronics:
    def __init__(self, amplifier: Amplifier, drive_hz: float = 1000.0):
        self.amp = amplifier
        self.drive_hz = float(drive_hz)

    def set_gain(self, gain: float) -> float:
        """Switch the amplifier to ``gain``; returns the settling time [s] before the next reading
        is the settled output at the new gain (GAIN_SWITCH_S + 7 tau; 0 if the gain is unchanged)."""
        g = float(gain)
        if not (math.isfinite(g) and g > 0):
            raise ValueError(f"Electronics.set_gain: gain must be > 0, got {gain!r}")
        if g == self.amp.gain:
            return 0.0
        self.amp = replace(self.amp, gain=g)
        return GAIN_SWITCH_S + 7.0 * self.amp.lowpass_tau_s

    @property
    def noise_v(self) -> float:
        return self.amp.noise_v

    @property
    def window_s(self) -> float:
        return self.amp.window_s

    def output_v(self, signal_v):
        """Noise-free settled output [V] for a differential input amplitude [V]."""
        return np.clip(self.amp.gain * np.asarray(signal_v, float), -self.amp.rail_v, self.amp.rail_v)

    def output_scalar_v(self, signal_v: float) -> float:
        """:meth:`output_v` of one signal, in scalars (a twin's field sensor at every reading): the
        same product and clip, NaN kept."""
        return self._clip_scalar(self.amp.gain * float(signal_v))

    def _clip_scalar(self, v: float) -> float:
        """np.clip of one output to the rails, NaN kept."""
        rail = self.amp.rail_v
        return v if v != v else min(max(v, -rail), rail)

    def is_saturated(self, volts, *, tol_v: float = SATURATION_TOL_V):
        return np.abs(np.asarray(volts, float)) >= self.amp.rail_v - tol_v

    def readings(self, signal_v, n: int, rng: np.random.Generator):
        """n noisy readings per signal (closed form): (..., n) volts."""
        s = np.asarray(signal_v, float)
        return self.noisy_readings(s, self.noise_draw(s.shape + (int(n),), rng))

    def noise_draw(self, shape, rng: np.random.Generator) -> np.ndarray:
        """The output noise of :meth:`readings` for readings of ``shape`` (signals' shape + (n,)),
        drawn before the signals are known (a batch of twin readings: twin.batch): the same draw."""
        return rng.standard_normal(shape) * self.noise_v

    def noisy_readings(self, signal_v, noise_v, *, amp: Amplifier | None = None) -> np.ndarray:
        """:meth:`readings` of the signals with that ``noise_v`` (:meth:`noise_draw`; shape signals' + (n,)),
        at ``amp`` (default the amplifier now): the same product, sum and clip."""
        a = self.amp if amp is None else amp
        s = np.asarray(signal_v, float)
        return np.clip(a.gain * s[..., None] + noise_v, -a.rail_v, a.rail_v)

    def reading_v(self, signal_v: float, rng: np.random.Generator) -> float:
        """:meth:`readings` of one signal, one reading, in scalars: the same draw (one standard
        normal from ``rng``), product and clip."""
        a = self.amp
        return self._clip_scalar(a.gain * float(signal_v) + float(rng.standard_normal((1,))[0]) * a.noise_v)

    def reading_samples(self, signal_v: float, rng: np.random.Generator | None = None, *,
                        sample_rate_hz: float = 200e3, window_s: float | None = None) -> float:
        """One reading simulated sample by sample through switch and low-pass."""
        a = self.amp
        window = self.window_s if window_s is None else window_s
        n = int(round(window * sample_rate_hz))
        t = np.arange(n) / sample_rate_hz
        ref = np.where(np.sin(2 * math.pi * self.drive_hz * t + 1e-9) >= 0, 1.0, -1.0)
        dt = 1.0 / sample_rate_hz
        alpha = 1.0 - math.exp(-dt / a.lowpass_tau_s)
        scale = math.sqrt((2.0 - alpha) / alpha)  # white noise per sample -> rms after the filter
        v_in = signal_v * ref
        if rng is not None:
            v_in = v_in + rng.standard_normal(n) * a.input_noise_v * scale
        amp_out = np.clip(a.gain * v_in, -a.rail_v, a.rail_v)
        switched = amp_out * ref
        if rng is not None:
            switched = switched + rng.standard_normal(n) * a.output_noise_v * scale
        from scipy.signal import lfilter       # scipy.signal takes a process 1.5 s to import: only here
        y = lfilter([alpha], [1.0, -(1.0 - alpha)], switched)
        return float(np.clip(y[-1], -a.rail_v, a.rail_v))

    def measure(self, signal_v: float, n: int, rng: np.random.Generator, *, mode: str = "closed"):
        """n readings at one place: (readings (n,), mean, variance). The paper's ave() and var()."""
        if mode == "closed":
            r = self.readings(np.asarray(signal_v, float), n, rng)
        elif mode == "samples":
            r = np.array([self.reading_samples(float(signal_v), rng) for _ in range(int(n))])
        else:
            raise ValueError(f"unknown electronics mode {mode!r}; expected 'closed' or 'samples'")
        return r, float(r.mean()), float(r.var(ddof=1)) if n > 1 else 0.0
