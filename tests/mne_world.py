"""Test room: an independent world, calibration sessions simulated with MNE's own physics.

The fields share no code with megcal_core's forward path. Sensors are MNE's
coil definitions at their true (perturbed) ``loc``, integrated by MNE, and
the calibrator coils are magnetic dipoles whose field MNE computes. Two
private MNE functions do it, as MNE's own forward modelling does:
``mne.forward._make_forward._create_meg_coils`` (integration points of each
channel's coil type, ``accurate``) and
``mne.forward._compute_forward._magnetic_dipole_field_vec`` (the dipole
field, mu0 / 4 pi included, along each integration point's direction).

The disorder is what a real cooldown brings: positions off by up to 5 mm in
each coordinate, frames turned by up to 4 degrees about a random axis
(twist included), gains within 3%, the calibrator where a head sits (for a
Vectorview MNE's default head origin, (0, 0, 40) mm in device coordinates), mains with
harmonics, 1/f noise, a drive clock offset and no line frequency given. The
recordings are synthesised here too, not by ``megcal_core.simulate``.

A session is coil by coil (recording k drives coil k alone at the session's
drive frequency) or multiplexed (``blocks``: recording b drives every coil of
block b at once, each at its own frequency and phase, all off by the one drive
clock's offset), with the same noise, mains and offsets either way.

On request the planar gradiometers are imbalanced in all three terms, as
MNE's ``maxwell_filter`` models it: three point magnetometers (MNE's coil
type 2000, integrated by MNE) at the gradiometer's true ``loc[:3]`` along its
true ``ex``, ``ey``, ``ez``, weighted by ``100 * imbalance`` and scaled by
the channel's gain. Only the imbalances' sizes come from megcal_core
(:func:`megcal_core.simulate.plant_imbalance`).

megcal_core is used only for what a lab hands megcal, the nominal
:class:`Device` (from MNE's canonical layout, or from the ``mne.Info`` of an
on-scalp OPM array that :func:`opm_info` lays out), the :class:`Calibrator`
definition (the coil layout of ``megcal_core.simulate``) and the session with
its :class:`Block` design (which a lab would take from
:func:`megcal_core.plan.plan_drive`), for the truth as a ``Geometry`` that
the metrics compare against, and for the amplitude sd a design's regression
gives (:func:`megcal_core.plan.design_sigma`), from which the tests' bounds
are computed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mne
import numpy as np
from mne.forward._compute_forward import _magnetic_dipole_field_vec
from mne.forward._make_forward import _create_meg_coils
from scipy.spatial.transform import Rotation

from megcal_core.contract import Block, Calibrator, Coil, Session
from megcal_core.fif import canonical_device, device_from_info
from megcal_core.model import Geometry, Pose
from megcal_core.plan import design_sigma
from megcal_core.sensors import SensorArray
from megcal_core.simulate import calibrator_positions, plant_imbalance

# m, device frame: where a head sits. For a Vectorview MNE's default head origin; a CTF helmet
# sits lower on the head in its device frame, and at (0, 0, 40) mm the calibrator would touch it
HEAD_ORIGIN = {"neuromag": np.array([0.0, 0.0, 0.04]), "ctf151": np.array([0.0, 0.0, 0.02]), "ctf275": np.array([0.0, 0.0, 0.02]),
               "opm": np.array([0.0, 0.0, 0.04])}
OPM_NOISE = 3.4e-13  # T per sample at 1 kHz: 15 fT/sqrt(Hz), an on-scalp OPM's white noise


@dataclass(frozen=True)
class Lab:
    """What the lab's recordings carry besides the calibrator's field.

    ``mains`` (T) at ``line_frequency`` (Hz) with relative ``harmonics``;
    ``lines`` of ``(frequency Hz, amplitude T)``; ``noise_corner`` (Hz) of the
    1/f noise; ``clock_offset`` relative, of the drive generator.
    """

    line_frequency: float = 60.0
    mains: float = 1e-11
    harmonics: tuple[float, ...] = (1.0, 0.3, 0.1)
    lines: tuple[tuple[float, float], ...] = ()
    noise_corner: float = 2.0
    clock_offset: float = 7e-5


@dataclass(frozen=True)
class World:
    """A session in the independent world: what megcal is given, and the truth.

    ``design`` holds one :class:`Block` per recording with its true phases
    (rad) and duration (s), whether or not the session states them.
    """

    system: str
    info: mne.Info  # nominal geometry, as a lab's files carry it
    true_info: mne.Info
    device: object
    calibrator: Calibrator
    session: Session
    truth: Geometry
    amplitudes: np.ndarray  # (n_channels, n_coils) noiseless, along the drive reference
    noise: np.ndarray  # (n_channels,) white noise per sample (T or T/m)
    lab: Lab
    duration: float
    seed: int
    design: tuple[Block, ...]

    def recording(self, k: int) -> np.ndarray:
        """Recording ``k`` (coil ``k``'s, or block ``k``'s), float32, shape (n_channels, n_times)."""
        # its own noise stream per recording; a block never reuses a coil-by-coil recording's noise,
        # so that the two sessions of one helmet are independent measurements
        rng = np.random.default_rng([self.seed, (3000 if self.session.multiplexed else 1000) + k])
        sfreq, lab, block = self.session.sfreq, self.lab, self.design[k]
        n_ch, n = self.amplitudes.shape[0], int(round(block.duration * sfreq))
        t = np.arange(n) / sfreq
        f = np.asarray(block.frequencies)[:, None] * (1 + lab.clock_offset)
        data = self.amplitudes[:, block.coils] @ np.sin(2 * np.pi * f * t + np.asarray(block.phases)[:, None])
        white = rng.standard_normal((n_ch, n))
        freqs = np.fft.rfftfreq(n, 1 / sfreq)
        shaping = np.sqrt(1 + lab.noise_corner / np.maximum(freqs, sfreq / n))
        data += self.noise[:, None] * np.fft.irfft(np.fft.rfft(white, axis=1) * shaping, n=n, axis=1)
        scale = 1.0  # distant sources: a gradiometer sees about the field over a metre, in T/m
        tones = [(h * lab.line_frequency, lab.mains * a) for h, a in enumerate(lab.harmonics, 1) if lab.mains]
        for freq, amp in tones + list(lab.lines):
            data += scale * amp * rng.uniform(0.5, 1, (n_ch, 1)) * np.sin(2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi, (n_ch, 1)))
        data += 2e-9 * rng.uniform(-1, 1, (n_ch, 1)) * scale  # SQUID offsets
        return data.astype(np.float32)

    def amplitude_sigma(self) -> np.ndarray:
        """Amplitude sd (n_channels, n_coils) the noise gives under the design, phases known.

        The white noise through the design's regression
        (:func:`megcal_core.plan.design_sigma`: each block's drives with DC
        and drift), times the 1/f part at each coil's own frequency.
        """
        sigma = design_sigma(self.design, self.session.sfreq, self.noise)
        for block in self.design:
            sigma[:, block.coils] *= np.sqrt(1 + self.lab.noise_corner / np.asarray(block.frequencies))
        return sigma

    def recordings(self) -> list[np.ndarray]:
        return [self.recording(k) for k in range(len(self.design))]

    def kinds(self) -> np.ndarray:
        return np.array(self.truth.sensors.kinds)

    def move_coil(self, k: int, offset) -> None:
        """Coil ``k`` ``offset`` (m, device frame) from where the calibrator's definition puts it:
        its amplitudes become those of the moved coil, which megcal is not told of."""
        coil = self.calibrator.coils[k]
        centre = self.truth.pose.apply(np.array([coil.position]))
        moment = self.truth.pose.rotation @ np.array(coil.normal) * coil.moment
        gains = self.truth.sensors.gains / SensorArray.from_device(self.device).gains
        chs = [self.true_info["chs"][self.true_info.ch_names.index(c.name)] for c in self.device.channels]
        self.amplitudes[:, k] = _readings(chs, gains, centre + np.asarray(offset), moment[None])[:, 0]


def _calibrator(n_coils: int = 31, radius: float = 0.055, moment: float = 1e-7) -> Calibrator:
    """The calibrator a lab would define: coils on polyhedron vertices, normals outward."""
    pts = calibrator_positions(radius, n_coils)
    return Calibrator(id="cal-world", coils=[Coil(position=tuple(p), normal=tuple(p / radius), moment=moment) for p in pts])


def _perturb(info: mne.Info, picks, rng, displacement: float, angle: float):
    """A copy of ``info`` with each picked channel moved, turned and its frame kept orthonormal."""
    true_info = info.copy()
    for i in picks:
        loc = true_info["chs"][i]["loc"]
        # MNE's canonical frames are unit and orthogonal to 1e-4 only (a Vectorview magnetometer's ez
        # reads 0.99991): MNE's field scales with them, so the truth is their nearest rotation, or
        # the world's gains and normals would be labelled 1e-4 off (7 sd of a gain at 5 kHz)
        u, _, vt = np.linalg.svd(np.stack([loc[3:6], loc[6:9], loc[9:12]], axis=1))
        axis = rng.standard_normal(3)
        rot = Rotation.from_rotvec(axis / np.linalg.norm(axis) * rng.uniform(0, angle)).as_matrix()
        frame = rot @ (u @ vt)
        loc[:3] = loc[:3] + rng.uniform(-displacement, displacement, 3)
        loc[3:6], loc[6:9], loc[9:12] = frame[:, 0], frame[:, 1], frame[:, 2]
    return true_info


def make_world(
    system: str = "neuromag",
    *,
    seed: int = 0,
    lab: Lab | None = None,
    duration: float = 10.0,
    sfreq: float = 1000.0,
    drive_frequency: float = 12.5,
    noise: float = 1.1e-13,
    gradiometer_noise: float = 6.6e-12,
    n_coils: int = 31,
    calibrator_radius: float = 0.055,
    imbalance: tuple[float, float] | None = None,
    blocks: Sequence[Block] | None = None,
    displacement: float = 0.005,
    angle: float = np.deg2rad(4.0),
) -> World:
    """One session of ``system`` (``neuromag``, ``ctf151``, ``ctf275`` or ``opm``: :func:`opm_info`) in the independent world.

    ``noise`` (T) and ``gradiometer_noise`` (T/m) are white noise per sample:
    5 fT/sqrt(Hz) and 3 fT/cm/sqrt(Hz) at 1 kHz. ``imbalance``: a range of
    fractions of a pickup loop's response (e.g. ``(1e-3, 1e-2)``), as
    :func:`megcal_core.simulate.plant_imbalance` takes it; None: balanced.
    ``blocks``: a multiplexed design (``drive_frequency`` then unused); a
    block's recording lasts its ``duration`` (else ``duration``), and a block
    without phases is driven at phases drawn uniformly, which the session then
    leaves to the lock-in. One ``seed`` is one helmet, however it is driven.
    ``calibrator_radius`` (m): of the sphere the coils sit on, about the head origin.
    ``displacement`` (m, each axis) and ``angle`` (rad, about a random axis,
    so twist included) bound each sensor's disorder.
    """
    rng = np.random.default_rng(seed)
    lab = lab or Lab()
    if system == "opm":
        info = opm_info()
        device = device_from_info(info, "world-opm", name="on-scalp OPM array")
    else:
        device = canonical_device(system, f"world-{system}")
        info = mne.channels.read_meg_canonical_info(system, verbose="error")
    picks = [info.ch_names.index(c.name) for c in device.channels]
    true_info = _perturb(info, picks, rng, displacement, angle)
    gains = 1 + rng.uniform(-0.03, 0.03, len(picks))
    calibrator = _calibrator(n_coils, calibrator_radius)
    pose = Pose(Rotation.from_rotvec(rng.uniform(-0.1, 0.1, 3)).as_matrix(), HEAD_ORIGIN[system] + rng.uniform(-0.003, 0.003, 3))
    centres = pose.apply(np.array([c.position for c in calibrator.coils]))
    moments = (pose.rotation @ np.array([c.normal for c in calibrator.coils]).T).T * np.array([c.moment for c in calibrator.coils])[:, None]
    amplitudes = _readings([true_info["chs"][i] for i in picks], gains, centres, moments)
    truth = _truth(device, true_info, picks, gains, pose, n_coils)
    if imbalance is not None:
        b = plant_imbalance(truth.sensors, np.random.default_rng([seed, 13]), imbalance)
        truth = Geometry(truth.sensors.replace(imbalance=b), pose, truth.intensities)
        amplitudes = amplitudes + gains[:, None] * _imbalance_readings([true_info["chs"][i] for i in picks], b, centres, moments)
    noise_level = np.where([c.resolved_kind == "planar_gradiometer" for c in device.channels], gradiometer_noise, noise)
    if blocks is None:
        design = tuple(Block(coils=[k], frequencies=[drive_frequency], phases=[0.4], duration=duration) for k in range(n_coils))
        session = Session(device=device.id, calibrator=calibrator.id, sfreq=sfreq, drive_frequency=drive_frequency, drive_phase=0.4)
    else:
        phase_rng = np.random.default_rng([seed, 21])  # apart from the helmet's stream: the same helmet as coil by coil
        design = tuple(b.model_copy(update={
            "phases": b.phases if b.phases is not None else phase_rng.uniform(0, 2 * np.pi, len(b.coils)).tolist(),
            "duration": b.duration or duration,
        }) for b in blocks)
        session = Session(device=device.id, calibrator=calibrator.id, sfreq=sfreq, blocks=list(blocks))
    return World(system, info, true_info, device, calibrator, session, truth, amplitudes, noise_level, lab, duration, seed, design)


def _readings(chs, gains, centres, moments) -> np.ndarray:
    """(n_channels, n_coils): MNE's reading of each channel ``chs`` (at its ``gains``) of each coil
    dipole at ``centres`` with ``moments`` (m, A m^2, device frame)."""
    fields = _magnetic_dipole_field_vec(centres, _create_meg_coils(chs, "accurate")).reshape(len(centres), 3, len(chs))
    return gains[:, None] * np.einsum("kdc,kd->ck", fields, moments)


def opm_info(n_sites: int = 80, coil_type: int = 8002, radius: float = 0.095) -> mne.Info:
    """An on-scalp OPM array as a lab's file would carry it: ``n_sites`` cells on a golden spiral over
    the upper hemisphere of ``radius`` (m) about the head origin, each with two channels of MNE's
    ``coil_type`` (8002: QuSpin Gen2), one reading radially and one tangentially (its ``ez`` the
    cell's ``ey``), as a dual-axis sensor reports them."""
    origin, k = HEAD_ORIGIN["opm"], np.arange(n_sites) + 0.5
    z = k / n_sites  # heights of equal areas over the upper hemisphere
    azimuth = np.pi * (3 - np.sqrt(5)) * k
    radial = np.column_stack([np.sqrt(1 - z**2) * np.cos(azimuth), np.sqrt(1 - z**2) * np.sin(azimuth), z])
    names, locs = [], []
    for i, ez in enumerate(radial):
        ex = np.cross([0.0, 0.0, 1.0], ez)
        ex = ex / np.linalg.norm(ex) if np.linalg.norm(ex) > 1e-9 else np.array([1.0, 0.0, 0.0])
        ey = np.cross(ez, ex)
        for axis, (a, b, c) in (("Z", (ex, ey, ez)), ("Y", (ez, ex, ey))):
            names.append(f"OPM{i:03d}{axis}")
            locs.append(np.concatenate([origin + radius * ez, a, b, c]))
    info = mne.create_info(names, 1000.0, "mag")
    for ch, loc in zip(info["chs"], locs):
        ch["loc"], ch["coil_type"] = loc, coil_type
    return info


def pickup_chs(chs, term: int) -> list[dict]:
    """MNE point magnetometers at each channel's ``loc[:3]`` along its ``ex``, ``ey`` or ``ez`` (term 0, 1, 2).

    The pickups of MNE's ``_get_grad_point_coilsets``: the frame is turned so
    that the point magnetometer's normal is the chosen axis.
    """
    out = []
    for ch in chs:
        ch = {**ch, "loc": ch["loc"].copy(), "coil_type": mne.io.constants.FIFF.FIFFV_COIL_POINT_MAGNETOMETER}
        frame = [ch["loc"][3:6].copy(), ch["loc"][6:9].copy(), ch["loc"][9:12].copy()]
        ch["loc"][9:12] = frame[term]
        ch["loc"][3 + 3 * term : 6 + 3 * term] = frame[2] if term < 2 else frame[term]
        out.append(ch)
    return out


def _imbalance_readings(chs, imbalance, centres, moments) -> np.ndarray:
    """``100 imbalance . (field along ex, ey, ez at loc[:3])`` of every channel for every coil, by MNE."""
    total = np.zeros((len(chs), len(centres)))
    for term in range(3):
        coils = _create_meg_coils(pickup_chs(chs, term), "accurate")
        field = _magnetic_dipole_field_vec(centres, coils).reshape(len(centres), 3, len(chs))
        total += 100.0 * imbalance[:, term, None] * np.einsum("kdc,kd->ck", field, moments)
    return total


def _truth(device, true_info, picks, gains, pose, n_coils) -> Geometry:
    nominal = SensorArray.from_device(device)
    locs = np.array([true_info["chs"][i]["loc"] for i in picks])
    rotations = np.stack([locs[:, 3:6], locs[:, 6:9], locs[:, 9:12]], axis=2)
    return Geometry(nominal.replace(positions=locs[:, :3], rotations=rotations, gains=nominal.gains * gains), pose, np.ones(n_coils))


def interference(world: World, n_times: int = 200, *, seed: int = 0, n_dipoles: int = 6, homogeneous: float = 1e-9) -> np.ndarray:
    """External interference on the true sensors, by MNE: far dipoles and homogeneous fields.

    ``n_dipoles`` random dipoles 2-5 m away with random time courses (1 A m^2
    scale) and a homogeneous field of random direction with a random time
    course of ``homogeneous`` T scale, read by MNE's accurate integration
    points at the true ``loc``, with the true gains and (through MNE point
    magnetometers, :func:`pickup_chs`) the true imbalances.

    Returns
    -------
    data : ndarray, shape (n_channels, n_times)
        T or T/m, in the order of ``world.device.channels``.
    """
    rng = np.random.default_rng([world.seed, 77, seed])
    picks = [world.true_info.ch_names.index(c.name) for c in world.device.channels]
    chs = [world.true_info["chs"][i] for i in picks]
    direction = rng.standard_normal((n_dipoles, 3))
    centres = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(2, 5, (n_dipoles, 1))
    courses = rng.standard_normal((n_dipoles, 3, n_times))
    field = rng.standard_normal((3, n_times)) * homogeneous
    sensors = world.truth.sensors
    coil_sets = [(_create_meg_coils(chs, "accurate"), None)]
    coil_sets += [(_create_meg_coils(pickup_chs(chs, term), "accurate"), 100.0 * sensors.imbalance[:, term]) for term in range(3)]
    data = np.zeros((len(chs), n_times))
    for coils, weight in coil_sets:
        lead = _magnetic_dipole_field_vec(centres, coils).reshape(n_dipoles, 3, len(chs))
        part = np.einsum("dcn,dct->nt", lead, courses)
        # a homogeneous field: each channel reads the sum over its points of weight * direction . B
        part += np.array([np.sum(c["w"][:, None] * c["cosmag"], axis=0) for c in coils]) @ field
        data += part if weight is None else weight[:, None] * part
    return sensors.gains[:, None] * data


def truth_document(document, sensors: SensorArray, imbalance_scale: float = 1.0):
    """``document`` with the true geometry, gains and (times ``imbalance_scale``) imbalances of ``sensors``.

    What a fine-calibration file written from the truth holds; ``imbalance_scale=0`` is the truth balanced.
    """
    chs = []
    for c, p, R, g, b in zip(document.channels, sensors.positions, sensors.rotations, sensors.gains, sensors.imbalance):
        update = {"position": tuple(p), "ex": tuple(R[:, 0]), "ey": tuple(R[:, 1]), "normal": tuple(R[:, 2]), "gain": float(g)}
        if c.imbalance is not None:
            update["imbalance"] = [float(x) for x in imbalance_scale * b[: len(c.imbalance)]]
        chs.append(c.model_copy(update=update))
    return document.model_copy(update={"channels": chs, "bads": []})
