"""The simulator's flex model (the flexmap): smooth, gantry-angle-dependent perturbations of the ideal
orbit in the frame that rotates with the gantry, their presets and JSON form, and
:func:`perturb_orbit`, which turns a nominal orbit into the true one (docs/GEOMETRY.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .geometry import GeometryError, Orbit, rot_x, rot_y, rot_z


#: Physical perturbation channels of the flexmap model, in the frame that rotates with the gantry:
#: source and detector displacements along u (lateral), v (axial) and w (along the beam, toward the
#: source), mm; detector rotations eta, theta, phi (degrees in presets and files).
FLEX_CHANNELS: tuple[str, ...] = (
    "source_u", "source_v", "source_w", "detector_u", "detector_v", "detector_w", "eta", "theta", "phi",
)
FLEX_UNITS: dict[str, str] = {c: ("deg" if c in ("eta", "theta", "phi") else "mm") for c in FLEX_CHANNELS}


@dataclass
class FlexChannel:
    """One channel: ``offset + sum_k (cos[k-1] cos(k g) + sin[k-1] sin(k g)) + N(0, jitter)``."""

    offset: float = 0.0
    cos: Sequence[float] = ()
    sin: Sequence[float] = ()
    jitter: float = 0.0

    def evaluate(self, gantry: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """The channel's values at the given gantry angles.

        Parameters
        ----------
        gantry : array_like
            Gantry angles, rad.
        rng : numpy.random.Generator or None
            Draws the jitter (None: no jitter).

        Returns
        -------
        ndarray
            Values of ``gantry``'s shape, in the channel's units (:data:`FLEX_UNITS`: mm or deg).
        """
        g = np.asarray(gantry, float)
        out = np.full(g.shape, float(self.offset))
        for k, a in enumerate(self.cos, start=1):
            out += a * np.cos(k * g)
        for k, b in enumerate(self.sin, start=1):
            out += b * np.sin(k * g)
        if self.jitter and rng is not None:
            out += rng.normal(0.0, self.jitter, g.shape)
        return out

    def to_dict(self) -> dict:
        """The channel's terms, as a flexmap JSON file holds them (docs/GEOMETRY.md).

        Returns
        -------
        dict
            ``offset``, ``cos``, ``sin`` (lists), ``jitter``; mm or deg.
        """
        return dict(offset=float(self.offset), cos=[float(x) for x in self.cos],
                    sin=[float(x) for x in self.sin], jitter=float(self.jitter))


@dataclass
class FlexModel:
    """A smooth, gantry-angle-dependent perturbation of the ideal orbit (the flexmap), plus jitter.

    Gravity acts along world -z; in the rotating frame its lateral component goes as sin(g) and
    its along-beam component as cos(g), so sag appears as first harmonics, with second harmonics
    for arm torsion and bearing run-out. Amplitudes in mm and degrees.
    """

    channels: dict[str, FlexChannel] = field(default_factory=dict)
    name: str = "custom"

    def __post_init__(self):
        for k in self.channels:
            if k not in FLEX_CHANNELS:
                raise GeometryError(f"unknown flexmap channel {k!r}; expected one of {', '.join(FLEX_CHANNELS)}")

    @classmethod
    def preset(cls, name: str) -> "FlexModel":
        """One of the presets (:data:`FLEX_PRESETS`, docs/GEOMETRY.md).

        Parameters
        ----------
        name : str
            ``linac`` or ``carm``.

        Returns
        -------
        FlexModel
            The model, named ``name``.

        Raises
        ------
        GeometryError
            An unknown preset.
        """
        if name not in FLEX_PRESETS:
            raise GeometryError(f"unknown flexmap preset {name!r}; choose from {', '.join(FLEX_PRESETS)}")
        return cls({k: FlexChannel(**v) for k, v in FLEX_PRESETS[name].items()}, name=name)

    def scaled(self, factor: float) -> "FlexModel":
        """A copy with every term (offsets, harmonics, jitter) multiplied by ``factor``.

        Parameters
        ----------
        factor : float
            The scale.

        Returns
        -------
        FlexModel
            The scaled model, named ``<name>x<factor>``.
        """
        ch = {k: FlexChannel(c.offset * factor, [a * factor for a in c.cos], [b * factor for b in c.sin],
                             c.jitter * factor) for k, c in self.channels.items()}
        return FlexModel(ch, name=f"{self.name}x{factor:g}")

    def set(self, channel: str, **kw) -> "FlexModel":
        """Return a copy with one channel's terms replaced (``offset``, ``cos``, ``sin``, ``jitter``).

        Parameters
        ----------
        channel : str
            One of :data:`FLEX_CHANNELS`.
        **kw
            The terms to replace, mm or deg (the others stay).

        Returns
        -------
        FlexModel
            The copy.

        Raises
        ------
        GeometryError
            An unknown channel.
        """
        if channel not in FLEX_CHANNELS:
            raise GeometryError(f"unknown flexmap channel {channel!r}")
        ch = dict(self.channels)
        base = ch.get(channel, FlexChannel())
        ch[channel] = FlexChannel(**{**base.to_dict(), **kw})
        return FlexModel(ch, name=self.name)

    def evaluate(self, gantry: np.ndarray, seed: int | None = 0) -> dict[str, np.ndarray]:
        """Channel values at the given gantry angles (radians): mm and degrees.

        Parameters
        ----------
        gantry : array_like
            Gantry angles, rad.
        seed : int or None
            Seed of the jitter's generator (default 0: the same jitter each call).

        Returns
        -------
        dict
            ``{channel: ndarray}`` for every one of :data:`FLEX_CHANNELS` (0 where the model has
            none), mm or deg.
        """
        rng = np.random.default_rng(seed)
        g = np.asarray(gantry, float)
        return {c: (self.channels[c].evaluate(g, rng) if c in self.channels else np.zeros(g.shape))
                for c in FLEX_CHANNELS}

    def to_dict(self) -> dict:
        """The model as a flexmap JSON file holds it (docs/GEOMETRY.md); :meth:`from_dict` reads it.

        Returns
        -------
        dict
            ``name``, ``units`` (:data:`FLEX_UNITS`) and ``channels`` (:meth:`FlexChannel.to_dict`).
        """
        return {"name": self.name, "units": FLEX_UNITS, "channels": {k: c.to_dict() for k, c in self.channels.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "FlexModel":
        """From the dict of a flexmap JSON file (or :meth:`to_dict`), checked strictly: unknown keys
        (``"chanels"``, a misspelt channel) and values that are not finite numbers in range are
        errors, and ``"channels"`` must be present (docs/PHANTOM.md, "Schema (strict)").

        Parameters
        ----------
        d : dict
            The parsed JSON.

        Returns
        -------
        FlexModel
            The model.

        Raises
        ------
        GeometryError
            A key or value the schema refuses, or a channel's units not its own.
        """
        from .validate import ValidationError, check_schema

        try:
            check_schema(d, _flex_json_spec(), "flexmap")
        except ValidationError as e:
            raise GeometryError(str(e)) from None
        for k, u in d.get("units", {}).items():
            if k in FLEX_UNITS and u != FLEX_UNITS[k]:
                raise GeometryError(f"flexmap.units.{k}: channel {k} is in {FLEX_UNITS[k]}, not {u!r}")
        return cls({k: FlexChannel(**v) for k, v in d["channels"].items()}, name=d.get("name", "custom"))

    @classmethod
    def from_spec(cls, spec: str) -> "FlexModel":
        """A preset name, ``none``, or the path of a JSON file of channel terms (docs/GEOMETRY.md).

        Parameters
        ----------
        spec : str
            ``none``, a preset name (:data:`FLEX_PRESETS`) or a file's path.

        Returns
        -------
        FlexModel
            The model (``none``: no channels).

        Raises
        ------
        GeometryError
            Neither a preset nor a file, or a file that cannot be read or that :meth:`from_dict`
            refuses (over 1 MiB, not JSON).
        """
        from pathlib import Path

        if spec == "none":
            return cls(name="none")
        if spec in FLEX_PRESETS:
            return cls.preset(spec)
        p = Path(spec)
        if not p.is_file():
            raise GeometryError(f"flexmap {spec!r} is neither a preset ({', '.join(FLEX_PRESETS)}, none) nor a file")
        from .validate import load_json_file

        return load_json_file(p, "flexmap", cls.from_dict, GeometryError, 1 << 20, "1 MiB")


def _flex_json_spec():
    """The schema of a flexmap JSON file: ``name``, ``units`` (as :data:`FLEX_UNITS`) and
    ``channels``, each channel's ``offset`` and ``jitter`` and up to 32 ``cos``/``sin`` harmonics,
    mm or degrees, at most 1000 in magnitude (jitter >= 0)."""
    from .validate import List, Map, Num, Obj, Str

    amp = Num(-1000.0, 1000.0)
    channel = Obj({"offset": amp, "cos": List(amp, max_len=32), "sin": List(amp, max_len=32),
                   "jitter": Num(0.0, 1000.0)})
    return Obj({"name": Str(max_len=500), "units": Map(Str(("mm", "deg")), keys=FLEX_CHANNELS),
                "channels": Map(channel, keys=FLEX_CHANNELS)}, required=("channels",))


#: Presets (docs/GEOMETRY.md). "linac": an Elekta XVI-like kV arm, flex up to ~2 mm, in-plane
#: rotation ~0.3 deg, tilts ~0.5 deg. "carm": a mobile C-arm with Daly et al. 2008's magnitudes
#: (piercing point up to ~16 mm in u and ~10 mm in v, source/detector 6-8 mm, angles 2.9/1.9/0.8 deg).
FLEX_PRESETS: dict[str, dict[str, dict]] = {
    "linac": {
        "source_u": dict(offset=0.2, sin=[0.8, 0.1], jitter=0.02),
        "source_v": dict(offset=0.1, cos=[0.5, 0.1], jitter=0.02),
        "source_w": dict(cos=[0.8, 0.2], jitter=0.05),
        "detector_u": dict(offset=0.3, sin=[1.6, 0.2], cos=[0.0, 0.15], jitter=0.02),
        "detector_v": dict(offset=-0.4, cos=[1.2, 0.2], sin=[0.2], jitter=0.02),
        "detector_w": dict(cos=[1.5, 0.3], jitter=0.05),
        "eta": dict(offset=0.1, cos=[0.2], sin=[0.1], jitter=0.005),
        "theta": dict(offset=0.2, cos=[0.3, 0.05], jitter=0.01),
        "phi": dict(offset=-0.1, sin=[0.4, 0.05], jitter=0.01),
    },
    "carm": {
        "source_u": dict(offset=1.0, sin=[6.0, 0.8], jitter=0.1),
        "source_v": dict(offset=0.5, cos=[4.0, 0.6], jitter=0.1),
        "source_w": dict(cos=[5.0, 1.0], jitter=0.2),
        "detector_u": dict(offset=1.0, sin=[7.0, 1.0], jitter=0.1),
        "detector_v": dict(offset=-0.8, cos=[5.0, 0.8], jitter=0.1),
        "detector_w": dict(cos=[6.0, 1.0], jitter=0.2),
        "eta": dict(offset=0.1, cos=[0.6], sin=[0.2], jitter=0.02),
        "theta": dict(offset=0.3, cos=[1.6, 0.2], jitter=0.05),
        "phi": dict(offset=-0.2, sin=[2.5, 0.3], jitter=0.05),
    },
}


def perturb_orbit(nominal: Orbit, model: FlexModel, seed: int | None = 0) -> Orbit:
    """Apply a flexmap model to an orbit and return the true orbit.

    The channels act in each view's own frame (u lateral, v axial, w toward the source): the source
    moves by ``(source_u, source_v, source_w)``; the panel moves by ``(detector_u, detector_v,
    detector_w)`` and turns about its own centre by ``Ry(phi) Rx(theta) Rz(eta)``. The gantry angle
    (the source's azimuth) is the nominal one plus the source's lateral shift.

    Parameters
    ----------
    nominal : Orbit
        The ideal orbit.
    model : FlexModel
        The perturbation (mm, deg).
    seed : int or None
        Seed of the jitter (default 0).

    Returns
    -------
    Orbit
        The true orbit, on the nominal's detector.
    """
    vals = model.evaluate(nominal.param("gantry"), seed)
    rot = nominal.rotations()  # rows: u, v, w of each view in world
    u_ax, v_ax, w_ax = rot[:, 0], rot[:, 1], rot[:, 2]
    frame = np.stack([u_ax, v_ax, w_ax], -1)  # columns: local -> world
    src = nominal.source_positions() + np.einsum("nij,nj->ni", frame, np.stack(
        [vals["source_u"], vals["source_v"], vals["source_w"]], -1))
    centre = nominal.detector_centers() + np.einsum("nij,nj->ni", frame, np.stack(
        [vals["detector_u"], vals["detector_v"], vals["detector_w"]], -1))
    q = rot_y(np.radians(vals["phi"])) @ rot_x(np.radians(vals["theta"])) @ rot_z(np.radians(vals["eta"]))
    new_frame = frame @ q  # columns: new u, v, w in world
    nu, nv = new_frame[:, :, 0], new_frame[:, :, 1]
    c = nominal.detector.center_mm
    origin = centre - c[0] * nu - c[1] * nv
    return Orbit.from_source_detector(src, origin, nu, nv, nominal.detector)
