"""Loading scenarios: a file or a shipped name (:func:`load`), TOML text (:func:`loads`) or
a dict (:func:`from_dict`), validated strictly, all at load time; the validated
:class:`Scenario` and its edited copies (:meth:`Scenario.with_controllers`,
:func:`with_barrier`).  Every error a user can cause is a :class:`ScenarioError` whose
message names the file and the field, e.g.
``roundabout.toml: vehicles[2].route: unknown route 'nort_east' (known: ...)``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from bullet_cbf import seeds
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.perception.sensing import NoiseParams
from bullet_cbf.scenario.checks import check_scenario
from bullet_cbf.scenario.spec import MAX_EVENTS, MAX_VEHICLES, ScenarioSpec, VehicleSpec
from bullet_cbf.scenario.validation import (
    MAX_DEPTH,
    ScenarioError,
    check_size,
    field_path,
    first_error,
    validate_strict,
)


class Scenario:
    """A validated scenario: the spec, its track geometry, and its source text."""

    def __init__(
        self,
        spec: ScenarioSpec,
        source: str,
        text: str,
        base_dir: Path | None = None,
        cli_controllers: frozenset[str] = frozenset(),
    ) -> None:
        self.spec = spec
        self.source = source
        """File name shown in error messages."""
        self.text = text
        self.sha256 = hashlib.sha256(text.encode()).hexdigest()
        self.base_dir = base_dir
        """The scenario file's folder: relative controller file paths in the file resolve
        against it (None: the current folder, for text and dicts)."""
        self.cli_controllers = cli_controllers
        """Vehicles whose controller came from :meth:`with_controllers` (``--controller``):
        their relative controller paths resolve against the current folder."""
        self.track = spec.track.build()
        self.vehicle_ids = [v.id for v in spec.vehicles]

    @functools.cached_property
    def noise(self) -> NoiseParams:
        """The ``[noise]`` section, typed: validated (strictly) once, by the load-time checks
        (:func:`~bullet_cbf.scenario.checks.check_scenario`), which read it first."""
        return validate_strict(NoiseParams, self.spec.noise)

    def vehicle(self, vid: str) -> VehicleSpec:
        for v in self.spec.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    def resolve(self, v: VehicleSpec, field: str) -> Any:
        value = getattr(v, field)
        return getattr(self.spec.defaults, field) if value is None else value

    def controller_base(self, vid: str | None = None) -> Path | None:
        """The folder that a relative ``path/to/file.py:Class`` of ``vid``'s controller
        (or of an event's, ``vid`` None) resolves against."""
        return None if vid in self.cli_controllers else self.base_dir

    def trial_seed(self, seed: int | None = None) -> int:
        """The seed of a trial: ``seed`` (a whole number >= 0), or the file's ``seed`` when
        None; ScenarioError otherwise."""
        try:
            return seeds.check(self.spec.seed if seed is None else seed)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None

    def starts(self, seed: int) -> dict[str, float]:
        """Start arc length of every car [m]; random ranges drawn from ``seed``."""
        rng = seeds.rng(seed, "starts")
        out = {}
        for v in self.spec.vehicles:
            route = self.track.route(v.route)
            d = v.start.distance_to_merge
            if v.start.s is not None:
                out[v.id] = v.start.s
            else:
                lo, hi = d if isinstance(d, tuple) else (d, d)
                out[v.id] = route.merge_s - float(rng.uniform(lo, hi))
        return out

    def with_controllers(self, overrides: dict[str, str]) -> Scenario:
        """A copy with some cars' controllers replaced (``--controller VEHICLE=SPEC``)."""
        vehicles = []
        for v in self.spec.vehicles:
            vehicles.append(
                v.model_copy(update={"controller": overrides[v.id], "params": {}})
                if v.id in overrides
                else v
            )
        spec = self.spec.model_copy(update={"vehicles": vehicles})
        extra = "".join(f"\n# --controller {k}={s}" for k, s in sorted(overrides.items()))
        return Scenario(
            spec,
            self.source,
            self.text + extra,
            self.base_dir,
            self.cli_controllers | frozenset(overrides),
        )


def with_barrier(sc: Scenario, form: str) -> Scenario:
    """The scenario with every car in barrier form ``form`` (``hocbf``, ``paper`` or ``brake``).

    Built with :func:`from_dict`, so its text is the JSON of the edited spec (what a
    batch folder stores and its workers re-read).
    """
    data = sc.spec.model_dump(mode="json")
    data["defaults"]["barrier"] = form
    for v in data["vehicles"]:
        v["barrier"] = None
    return from_dict(data, f"{sc.source} (barrier {form})")


NOISE_FREE = {"position_std": 0.0, "speed_std": 0.0, "heading_std": 0.0, "motion_std": 0.0}
"""The ``[noise]`` entries :func:`without_noise` sets: exact sensors and no motion noise
(sensing rate, range, dropout and the trackers' tuning stay the scenario's)."""


def without_noise(sc: Scenario) -> Scenario:
    """The scenario with zero sensor and motion noise (:data:`NOISE_FREE`), built like
    :func:`with_barrier`."""
    data = sc.spec.model_dump(mode="json")
    data["noise"] = dict(data.get("noise") or {}) | NOISE_FREE
    return from_dict(data, f"{sc.source} (noise-free)")


def shipped_names() -> list[str]:
    """The names of the shipped scenarios (``scenarios/*.toml``)."""
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def find(name_or_path: str) -> Path:
    """A scenario file, or the shipped scenario of that name.

    A path that is a file wins; then, for a bare name, the file ``NAME.toml`` in the
    current folder (so ``./roundabout.toml`` wins over the shipped ``roundabout``); then
    a shipped name (so that a folder named like a shipped scenario, e.g.
    ``runs/ramp_merge`` seen as ``ramp_merge``, does not hide it); then any other path
    (reading it gives the error).
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    local = Path(f"{name_or_path}.toml")
    if path.suffix != ".toml" and local.is_file():
        return local
    shipped = SCENARIOS_DIR / f"{name_or_path}.toml"
    if path.suffix != ".toml" and shipped.is_file():
        return shipped
    if path.suffix == ".toml" or path.exists() or path.is_symlink():
        return path
    known = ", ".join(shipped_names())
    raise ScenarioError(f"{name_or_path}: no such scenario file or shipped scenario ({known})")


def is_shipped(path: Path) -> bool:
    """True for a file of the shipped ``scenarios/`` folder."""
    return Path(path).resolve().parent == SCENARIOS_DIR.resolve()


def load(name_or_path: str | Path, base_dir: Path | None = None) -> Scenario:
    """Load and validate a scenario file (or a shipped scenario by name).

    Relative controller file paths in it resolve against ``base_dir``, by default the
    file's own folder.  Only a regular file of at most :data:`MAX_FILE_BYTES` is read
    (a FIFO, a device or a folder is refused before anything is read).
    """
    path = find(str(name_or_path))
    source = path.name
    try:
        raw = read_regular(path, MAX_FILE_BYTES)
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read: {exc.strerror}") from None
    except ValueError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    return loads(decode(raw, source), source, base_dir or path.resolve().parent)


MAX_FILE_BYTES = 4 * 2**20
"""The largest scenario file or text [bytes] (the shipped ones are 2–5 kB)."""


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes; else
    ValueError saying what it is (opened without blocking, so a FIFO with no writer
    cannot hang the reader; OSError when it cannot be opened)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kinds = {stat.S_ISDIR: "a folder", stat.S_ISFIFO: "a FIFO", stat.S_ISSOCK: "a socket"}
            kind = next((k for test, k in kinds.items() if test(mode)), "a device")
            raise ValueError(f"is {kind}, not a regular file")
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"larger than {limit} bytes: not a scenario file")
    return data


BOMS = {
    b"\xff\xfe\x00\x00": "UTF-32",
    b"\x00\x00\xfe\xff": "UTF-32",
    b"\xff\xfe": "UTF-16",
    b"\xfe\xff": "UTF-16",
}
"""Byte-order marks of encodings that are not UTF-8 (TOML files are UTF-8)."""


def decode(raw: bytes, source: str) -> str:
    """Scenario file bytes as text (UTF-8, as TOML requires; a UTF-8 byte-order mark is
    dropped); ScenarioError naming the encoding or the first bad byte if not."""
    for bom, name in BOMS.items():
        if raw.startswith(bom):
            raise ScenarioError(
                f"{source}: is {name} text (byte-order mark); TOML files are UTF-8: save it "
                f"as UTF-8"
            )
    if b"\x00" in raw:
        line = raw[: raw.index(b"\x00")].count(b"\n") + 1
        raise ScenarioError(
            f"{source}: NUL byte at line {line} (UTF-16 or binary data?); TOML files are UTF-8 text"
        )
    try:
        return raw.decode("utf-8").removeprefix(BOM)
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScenarioError(
            f"{source}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line {line} "
            f"(TOML files are UTF-8)"
        ) from None


BOM = "\ufeff"
"""The byte-order mark, dropped from the start of a scenario text."""


def loads(text: str | bytes, source: str = "<string>", base_dir: Path | None = None) -> Scenario:
    """Validate scenario TOML text (``bytes``: decoded as a file's, :func:`decode`);
    ``source`` names it in error messages.

    ``base_dir``: where relative controller file paths resolve (default: the current
    folder).
    """
    if isinstance(text, bytes | bytearray):
        text = decode(bytes(text), source)
    if not isinstance(text, str):
        raise ScenarioError(
            f"{source}: scenario text must be str or bytes, got {type(text).__name__}"
        )
    if len(text) > MAX_FILE_BYTES:
        raise ScenarioError(f"{source}: longer than {MAX_FILE_BYTES} characters: not a scenario")
    text = text.removeprefix(BOM)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(
            f"{source}: not valid TOML: nested too deeply (at most {MAX_DEPTH} levels)"
        ) from None
    return from_dict(data, source, text, base_dir)


def from_text(text: str, source: str, base_dir: Path | None = None) -> Scenario:
    """A scenario from the text a batch folder stores (``scenario.toml``) or a worker is
    sent: TOML, or the JSON text of a scenario built with :func:`from_dict` (as
    :func:`with_barrier` makes)."""
    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise ScenarioError(f"{source}: not valid JSON scenario text: {exc}") from None
        return from_dict(data, source, text, base_dir)
    return loads(text, source, base_dir)


def from_dict(
    data: dict, source: str = "<dict>", text: str | None = None, base_dir: Path | None = None
) -> Scenario:
    """Validate a scenario given as a dict (the Python API's entry point)."""
    try:
        if not isinstance(data, dict):
            raise ScenarioError(f"(top level): must be a table, got {type(data).__name__}")
        check_size(data, {"vehicles": MAX_VEHICLES, "events": MAX_EVENTS})
        spec = validate_strict(ScenarioSpec, data)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    except ValidationError as exc:
        loc, msg = first_error(exc)
        raise ScenarioError(f"{source}: {field_path(loc)}: {msg}") from None
    except (RecursionError, ValueError) as exc:  # json.dumps: a circular reference
        raise ScenarioError(f"{source}: (top level): cannot read the data: {exc}") from None
    if text is None:  # after validation: every key is a string, nothing is circular
        text = json.dumps(data, sort_keys=True, default=str)
    try:
        scenario = Scenario(spec, source, text, base_dir)
    except ValueError as exc:
        raise ScenarioError(f"{source}: track: {exc}") from None
    check_scenario(scenario)
    return scenario
