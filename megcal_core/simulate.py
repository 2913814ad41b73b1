"""Simulation room: synthetic calibration sessions after the seed paper's section 4.1.

A helmet of point magnetometers on a spherical cap, a calibrator of 31 coils
on the vertices of a dodecahedron and its dual icosahedron, and a "cryogenic"
truth: each sensor displaced uniformly within a cube of side ``displacement``,
its normal's spherical angles moved uniformly within an interval of length
``angle_spread``, its gain ``1 + U(-gain_spread, gain_spread)``. Coils are
driven one by one or, given a block design, in groups at distinct
frequencies. Recordings are each driven coil's sinusoid times its true
amplitudes plus white noise, with the
faults of real SQUID data and real labs available on request (offsets, drift,
mains with harmonics, narrowband lines, 1/f noise, a drive clock offset, a
dead coil, flat, noisy or jumping channels).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .contract import Block, Calibrator, Channel, Coil, Device, Session
from .frames import euler_to_matrix, rotation_between, rotvec_to_matrix, spherical_to_unit, unit_to_spherical
from .initial import fit_sphere
from .io import recording_stem, write_session_dir
from .model import CalibratorModel, Geometry, Pose, predict
from .sensors import IMBALANCE_SCALE, SensorArray


def helmet_positions(n_sensors: int, radius: float = 0.11, max_polar: float = np.deg2rad(105)) -> np.ndarray:
    """``n_sensors`` points spread evenly (Fibonacci lattice) over a spherical cap (m)."""
    cos_max = np.cos(max_polar)
    i = np.arange(n_sensors) + 0.5
    z = 1 - (1 - cos_max) * i / n_sensors
    phi = np.pi * (3 - np.sqrt(5)) * i
    rho = np.sqrt(1 - z**2)
    return radius * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def calibrator_positions(radius: float = 0.055, n_coils: int = 31) -> np.ndarray:
    """Dodecahedron and icosahedron vertices on a sphere, the lowest dropped for the stand (m)."""
    g = (1 + np.sqrt(5)) / 2
    ico = [(0, s1, s2 * g) for s1 in (-1, 1) for s2 in (-1, 1)]
    ico = [p for c in ico for p in (c, (c[1], c[2], c[0]), (c[2], c[0], c[1]))]
    dod = [(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
    dod += [p for s1 in (-1, 1) for s2 in (-1, 1) for p in ((0, s1 / g, s2 * g), (s1 / g, s2 * g, 0), (s2 * g, 0, s1 / g))]
    pts = np.array(ico + dod, float)
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    order = np.argsort(-pts[:, 2], kind="stable")
    return radius * pts[order][:n_coils]


@dataclass(frozen=True)
class Faults:
    """What real recordings carry and clean simulations leave out.

    ``offset`` (T) is the scale of per-channel DC offsets, ``drift`` (T) the
    scale of a linear drift over the record, ``mains`` (T) the amplitude at
    ``mains_frequency`` (Hz), whose harmonics ``h = 1, 2, ...`` carry
    ``mains_harmonics[h - 1]`` times it. ``lines`` are stationary narrowband
    lines, ``(frequency Hz, amplitude T)``: rail traction, vibration, another
    instrument's mains. Each channel sees a line at a random phase and at 0.5
    to 1 times its amplitude. ``noise_corner`` (Hz) gives the noise a 1/f part:
    its power spectral density is ``white * (1 + noise_corner / f)``.
    ``clock_offset`` is the drive clock's relative error: the coils are driven
    at ``drive_frequency * (1 + clock_offset)``. ``dead_coils`` produce no
    field; ``flat_channels`` read zero; ``noisy_channels`` maps a channel to a
    noise factor; ``jump_channels`` get a flux jump of ``jump`` (T) mid-record.
    """

    offset: float = 0.0
    drift: float = 0.0
    mains: float = 0.0
    mains_frequency: float = 50.0
    mains_harmonics: tuple[float, ...] = (1.0,)
    lines: tuple[tuple[float, float], ...] = ()
    noise_corner: float = 0.0
    clock_offset: float = 0.0
    dead_coils: tuple[int, ...] = ()
    flat_channels: tuple[int, ...] = ()
    noisy_channels: dict = field(default_factory=dict)
    jump_channels: tuple[int, ...] = ()
    jump: float = 1e-10


@dataclass(frozen=True)
class SimulatedSession:
    """A synthetic session: the contract models, the truth and the recordings' recipe.

    ``design`` is the session's blocks with the true phases (rad) and each
    recording's duration (s): coil by coil, one block per coil at the drive
    frequency; ``true_phase`` is the coil-by-coil drive phase.
    """

    device: Device
    calibrator: Calibrator
    session: Session
    truth: Geometry
    amplitudes: np.ndarray  # (n_sensors, n_coils) noiseless lock-in amplitudes (T)
    noise: np.ndarray  # (n_sensors,) white noise per sample (T, or T/m for planar gradiometers)
    duration: float  # s
    true_phase: float
    faults: Faults
    seed: int
    design: tuple = ()

    @property
    def n_times(self) -> int:
        """Samples of a coil-by-coil recording (``duration`` at ``sfreq``)."""
        return int(round(self.duration * self.session.sfreq))

    def block_times(self, k: int) -> int:
        """Samples of recording ``k``."""
        return int(round(self.design[k].duration * self.session.sfreq))

    def amplitude_sigma(self) -> np.ndarray:
        """Standard errors (n_sensors, n_coils) of lock-in amplitudes of the noise at each coil's drive frequency.

        Those of a lone sinusoid in its recording; a block's joint regression
        adds the small correlation between its drives' regressors.
        """
        sigma = np.empty_like(self.amplitudes)
        for k, block in enumerate(self.design):
            for coil, f in zip(block.coils, block.frequencies):
                colour = np.sqrt(1 + self.faults.noise_corner / f)
                sigma[:, coil] = colour * self.noise * np.sqrt(2.0 / self.block_times(k))
        return sigma

    def noisy_amplitudes(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes with the Gaussian error a lock-in of white noise leaves, and their sigma."""
        sigma = self.amplitude_sigma()
        rng = np.random.default_rng(seed)
        return self.amplitudes + sigma * rng.standard_normal(self.amplitudes.shape), sigma

    def recording(self, k: int, dtype=np.float64) -> np.ndarray:
        """The samples (T) of every channel of recording ``k`` (coil by coil: while coil ``k`` is
        driven; in blocks: while block ``k``'s coils are), shape (n_channels, n_times)."""
        f, block = self.faults, self.design[k]
        rng = np.random.default_rng([self.seed, k])
        n_ch, n = len(self.device.channels), self.block_times(k)
        t = np.arange(n) / self.session.sfreq
        drive = np.asarray(block.frequencies)[:, None] * (1 + f.clock_offset)
        refs = np.sin(2 * np.pi * drive * t + np.asarray(block.phases)[:, None])  # (n_driven, n_times)
        amp = self.amplitudes[:, block.coils] * [c not in f.dead_coils for c in block.coils]
        scale = self.noise.copy()
        for ch, factor in f.noisy_channels.items():
            scale[ch] *= factor
        data = amp @ refs + scale[:, None] * _noise(rng, (n_ch, n), self.session.sfreq, f.noise_corner)
        if f.offset:
            data += f.offset * rng.uniform(-1, 1, n_ch)[:, None]
        if f.drift:
            data += f.drift * rng.uniform(-1, 1, n_ch)[:, None] * (t / t[-1])
        lines = [(h * f.mains_frequency, f.mains * rel) for h, rel in enumerate(f.mains_harmonics, 1) if f.mains]
        for frequency, amplitude in lines + list(f.lines):
            gains = amplitude * (rng.uniform(0.5, 1, n_ch) if (frequency, amplitude) in f.lines else 1.0)
            data += np.reshape(gains, (-1, 1)) * np.sin(2 * np.pi * frequency * t + rng.uniform(0, 2 * np.pi, (n_ch, 1)))
        for ch in f.jump_channels:
            data[ch, n // 2 :] += f.jump
        data[list(f.flat_channels)] = 0.0
        return data.astype(dtype)

    def truth_document(self) -> dict:
        """The true geometry as plain JSON (helmet frame, SI units)."""
        s = self.truth.sensors
        return {
            "channels": [
                {"name": n, "position": p.tolist(), "normal": r[:, 2].tolist(), "gain": float(g)}
                | ({"imbalance": b.tolist()} if imbalanced else {})
                for n, p, r, g, b, imbalanced in zip(s.names, s.positions, s.rotations, s.gains, s.imbalance, s.imbalanced)
            ],
            "calibrator_pose": {
                "rotation": self.truth.pose.rotation.tolist(),
                "translation": self.truth.pose.translation.tolist(),
            },
            "intensities": self.truth.intensities.tolist(),
            "noise": self.noise.tolist(),
            "drive_phase": self.true_phase,
            "drive_phases": [float(p) for _, p in sorted((c, p) for b in self.design for c, p in zip(b.coils, b.phases))],
        }


def _noise(rng, shape, sfreq: float, corner: float) -> np.ndarray:
    """Gaussian noise of unit white level; with a 1/f part of power ``corner / f`` when ``corner`` > 0."""
    white = rng.standard_normal(shape)
    if corner <= 0:
        return white
    n = shape[-1]
    freqs = np.fft.rfftfreq(n, 1 / sfreq)
    shaping = np.sqrt(1 + corner / np.maximum(freqs, sfreq / n))  # the 1/f part flattens below 1/T
    return np.fft.irfft(np.fft.rfft(white, axis=-1) * shaping, n=n, axis=-1)


def simulate_session(
    n_sensors: int = 306,
    *,
    noise: float = 1.1e-13,
    seed: int = 0,
    duration: float = 10.0,
    sfreq: float = 1000.0,
    drive_frequency: float = 12.5,
    drive_phase: float = 0.0,
    phase_known: bool = True,
    moment: float = 1e-7,
    helmet_radius: float = 0.11,
    calibrator_radius: float = 0.055,
    n_coils: int = 31,
    displacement: float = 0.02,
    angle_spread: float = np.pi / 8,
    gain_spread: float = 0.05,
    intensity_spread: float = 0.0,
    pose_offset: float = 0.005,
    pose_angle: float = 0.1,
    faults: Faults | None = None,
    device: Device | None = None,
    accuracy: str = "accurate",
    gradiometer_noise: float | None = None,
    blocks: Sequence[Block] | None = None,
    imbalance: tuple[float, float] | None = None,
) -> SimulatedSession:
    """Simulate one calibration session.

    Parameters
    ----------
    n_sensors : int
        Point magnetometers on the helmet.
    noise : float
        White noise per sample (T); 1.1e-13 is 5 fT/sqrt(Hz) at 1 kHz.
    seed : int
    duration : float
        Seconds of each recording (a block's own ``duration`` overrides it).
    sfreq, drive_frequency : float
        Hz.
    drive_phase : float
        True phase (rad) of the drive reference, coil by coil.
    phase_known : bool
        Whether ``session.json`` states the drive phase; in blocks, every
        coil's phase (else only those the design gives).
    moment : float
        Coil moment (A m^2 per unit drive).
    helmet_radius, calibrator_radius : float
        m.
    displacement : float
        Side (m) of the cube each sensor moves within.
    angle_spread : float
        Length (rad) of the interval each spherical angle of a normal moves within.
    gain_spread : float
        Half-width of the uniform gain change.
    intensity_spread : float
        Half-width of a uniform change of each coil's intensity (0 in the paper).
    pose_offset, pose_angle : float
        Half-widths of the calibrator's position (m) and Euler angles (rad).
    faults : Faults | None
    device : Device | None
        The nominal device; by default ``n_sensors`` point magnetometers on a
        spherical cap of ``helmet_radius``.
    accuracy : {"point", "normal", "accurate"}
        MNE integration points used to simulate sensors with a ``coil_type``.
    gradiometer_noise : float | None
        White noise per sample of planar gradiometers (T/m); by default 60x
        ``noise``, as 3 fT/cm/sqrt(Hz) stands to 5 fT/sqrt(Hz).
    blocks : sequence of Block | None
        A multiplexed design (``drive_frequency`` and ``drive_phase`` then
        unused); a block without phases is driven at phases drawn uniformly
        after the geometry, so that a seed gives the same helmet for any design.
    imbalance : (float, float) | None
        Plant imbalances in all three terms of every planar gradiometer, each
        of a random sign and a size uniform in this range of the
        gradiometer's response to a homogeneous field through one pickup loop
        (see :func:`plant_imbalance`); e.g. ``(1e-3, 1e-2)``. None: balanced.

    Returns
    -------
    sim : SimulatedSession
    """
    rng = np.random.default_rng(seed)
    faults = faults or Faults()
    if device is None:
        nominal_pos = helmet_positions(n_sensors, helmet_radius)
        nominal_nrm = nominal_pos / np.linalg.norm(nominal_pos, axis=1, keepdims=True)
        names = tuple(f"PMAG{i + 1:03d}" for i in range(n_sensors))  # never a Neuromag name (MEG 0113, MEG0113)
        device = Device(
            id=f"sim-{n_sensors}",
            name=f"simulated {n_sensors}-channel helmet",
            channels=[Channel(name=n, position=tuple(p), normal=tuple(v)) for n, p, v in zip(names, nominal_pos, nominal_nrm)],
        )
    nominal = SensorArray.from_device(device, accuracy)
    n_sensors = len(nominal)
    coil_pos = calibrator_positions(calibrator_radius, n_coils)
    coil_nrm = coil_pos / np.linalg.norm(coil_pos, axis=1, keepdims=True)
    calibrator = Calibrator(
        id=f"cal{n_coils}",
        coils=[Coil(position=tuple(p), normal=tuple(n), moment=moment) for p, n in zip(coil_pos, coil_nrm)],
    )
    true_pos = nominal.positions + rng.uniform(-displacement / 2, displacement / 2, (n_sensors, 3))
    theta, phi = unit_to_spherical(nominal.normals)
    theta = theta + rng.uniform(-angle_spread / 2, angle_spread / 2, n_sensors)
    phi = phi + rng.uniform(-angle_spread / 2, angle_spread / 2, n_sensors)
    tilt = rotation_between(nominal.normals, spherical_to_unit(theta, phi))
    # a sensor that sees its twist about the normal is twisted by as much again
    twist = np.where(nominal.twist, rng.uniform(-angle_spread / 2, angle_spread / 2, n_sensors), 0.0)
    true_rot = tilt @ nominal.rotations @ rotvec_to_matrix(twist[:, None] * [0.0, 0.0, 1.0])
    sensors = nominal.replace(
        positions=true_pos,
        rotations=true_rot,
        gains=nominal.gains * (1 + rng.uniform(-gain_spread, gain_spread, n_sensors)),
    )
    if imbalance is not None:  # its own random stream: the rest of the truth stays that of the seed
        sensors = sensors.replace(imbalance=plant_imbalance(sensors, np.random.default_rng([seed, 13]), imbalance))
    helmet_center, _ = fit_sphere(nominal.positions)
    pose = Pose(
        euler_to_matrix(*rng.uniform(-pose_angle, pose_angle, 3)),
        helmet_center + rng.uniform(-pose_offset, pose_offset, 3),
    )
    intensities = 1 + rng.uniform(-intensity_spread, intensity_spread, n_coils)
    truth = Geometry(sensors, pose, intensities)
    amplitudes = predict(truth, CalibratorModel.from_contract(calibrator)).value
    grad_noise = 60 * noise if gradiometer_noise is None else gradiometer_noise
    channel_noise = np.where(np.array(nominal.kinds) == "planar_gradiometer", grad_noise, noise)
    design, drive = _drive_design(blocks, n_coils, drive_frequency, drive_phase, phase_known, duration, rng)
    session = Session(device=device.id, calibrator=calibrator.id, sfreq=sfreq, label=f"simulated cooldown, seed {seed}", **drive)
    session.design(n_coils)  # every coil in exactly one block
    return SimulatedSession(device, calibrator, session, truth, amplitudes, channel_noise, duration, drive_phase, faults, seed, design)


def _drive_design(blocks, n_coils, drive_frequency, drive_phase, phase_known, duration, rng) -> tuple[tuple, dict]:
    """The true design (every phase known) and the session's drive fields (phases left out when unknown)."""
    if blocks is None:
        design = tuple(Block(coils=[k], frequencies=[drive_frequency], phases=[drive_phase], duration=duration) for k in range(n_coils))
        return design, dict(drive_frequency=drive_frequency, drive_phase=drive_phase if phase_known else None)
    design = tuple(_true_block(b, duration, rng) for b in blocks)
    given = [t if phase_known or b.phases is not None else t.model_copy(update={"phases": None}) for b, t in zip(blocks, design)]
    return design, dict(blocks=given)


def _true_block(block: Block, duration: float, rng) -> Block:
    """``block`` with its true phases (given, or drawn) and its recording's duration (s)."""
    phases = block.phases if block.phases is not None else rng.uniform(0, 2 * np.pi, len(block.coils)).tolist()
    return block.model_copy(update={"phases": phases, "duration": block.duration or duration})


def plant_imbalance(sensors: SensorArray, rng, fraction=(1e-3, 1e-2), terms: int = 3) -> np.ndarray:
    """Random imbalances of the planar gradiometers, in MaxFilter's units.

    Each of the first ``terms`` terms has a random sign and a size uniform in
    ``fraction`` of what one of the gradiometer's pickup loops reads of a
    homogeneous field (the sum of its positive weights, 1/baseline: 59.5 per
    metre for a Vectorview gradiometer), divided by the convention's 100 per
    metre (:data:`~megcal_core.sensors.IMBALANCE_SCALE`). For a Vectorview,
    0.1-1% is 6e-4 to 6e-3.

    Returns
    -------
    imbalance : ndarray, shape (n_sensors, 3)
        Zero for every sensor but the planar gradiometers.
    """
    loop = np.sum(np.clip(sensors.weights, 0.0, None), axis=1)  # 1/m
    size = rng.uniform(*fraction, (len(sensors), 3)) * rng.choice([-1.0, 1.0], (len(sensors), 3))
    out = size * (loop / IMBALANCE_SCALE)[:, None]
    out[:, terms:] = 0.0
    return np.where(sensors.imbalanced[:, None], out, 0.0)


def write_simulated(path, sim: SimulatedSession, dtype=np.float64) -> Path:
    """Write a simulated session directory plus ``truth.json``.

    Recordings are generated and written one at a time (coil by coil: one
    per coil, ``coil_<k>.npy``; in blocks: ``block_<b>.npy``).
    """
    path = Path(path)
    write_session_dir(path, sim.device, sim.calibrator, sim.session, ())
    for k in range(len(sim.design)):
        np.save(path / f"{recording_stem(sim.session, k)}.npy", sim.recording(k, dtype), allow_pickle=False)
    (path / "truth.json").write_text(json.dumps(sim.truth_document(), indent=2) + "\n")
    return path
