"""Table definitions (spec 2) loaded from `assets/tables/<name>.yaml` or from a table file by path.

Tables are data: one YAML file per table, so adding a table needs no code change. The
fields are fixed by docs/INTERFACES.md ("Tables"); unknown or missing fields are an error,
not silently defaulted. A table is named either by its name under assets/tables (`square`)
or by the path of its YAML file (`my/tables/desk.yaml`, anything with a `/` or a `.yaml` /
`.yml` suffix; its `name` field must be the file's stem), so a user's table needs no file
added to the package.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path

import yaml

TABLES_DIR = Path(__file__).resolve().parents[2] / "assets" / "tables"
TABLE_KINDS = ("box", "round")

# The three tables the curriculum trains on (spec 2, first three rows); the others are the
# heavy / large / small evaluation variants.
DEFAULT_TABLES = ("square", "rectangle", "round")


@dataclass(frozen=True)
class TableSpec:
    """One table: a top (box or cylinder) with four legs hanging from its bottom face."""

    name: str
    kind: str  # "box" | "round"
    size: tuple[float, float]  # [width, depth] of the top (m); round: [2R, 2R]
    thickness: float  # top thickness (m); the table body's frame is the top's centre
    top_mass: float  # kg
    leg_size: tuple[float, float]  # leg cross-section (m)
    leg_length: float  # m, from the top's bottom face down
    leg_inset: float  # m, leg centre from the top's edge (round: along the diagonals)
    leg_mass: float  # kg per leg

    def validate(self) -> None:
        if self.kind not in TABLE_KINDS:
            raise ValueError(f"table {self.name!r}: kind must be one of {TABLE_KINDS}, got {self.kind!r}")
        if len(self.size) != 2 or min(self.size) <= 0:
            raise ValueError(f"table {self.name!r}: size must be two positive numbers, got {self.size!r}")
        if self.kind == "round" and abs(self.size[0] - self.size[1]) > 1e-9:
            raise ValueError(f"table {self.name!r}: a round table's size must be [2R, 2R], got {self.size!r}")
        for name in ("thickness", "top_mass", "leg_length", "leg_mass"):
            if getattr(self, name) <= 0:
                raise ValueError(f"table {self.name!r}: {name} must be > 0, got {getattr(self, name)!r}")
        if len(self.leg_size) != 2 or min(self.leg_size) <= 0:
            raise ValueError(f"table {self.name!r}: leg_size must be two positive numbers, got {self.leg_size!r}")
        if not 0 < self.leg_inset < min(self.size) / 2:
            raise ValueError(
                f"table {self.name!r}: leg_inset must be in (0, {min(self.size) / 2}), got {self.leg_inset!r}"
            )

    @property
    def standing_centre_height(self) -> float:
        """Height of the top's centre when the legs stand on the floor (0.84 m for spec 2)."""
        return self.leg_length + 0.5 * self.thickness

    def leg_positions(self) -> list[tuple[float, float]]:
        """xy of the four leg centres in the table frame."""
        if self.kind == "box":
            hx = self.size[0] / 2 - self.leg_inset
            hy = self.size[1] / 2 - self.leg_inset
        else:  # on the diagonals, leg_inset in from the rim
            r = self.size[0] / 2 - self.leg_inset
            hx = hy = r / 2**0.5
        return [(sx * hx, sy * hy) for sx in (-1, 1) for sy in (-1, 1)]


TABLE_SUFFIXES = (".yaml", ".yml")


def is_table_path(table: str) -> bool:
    """True when `table` names a table file by path rather than a table of assets/tables."""
    return "/" in table or table.endswith(TABLE_SUFFIXES)


def table_file(table: str) -> Path:
    """The YAML file of a table name or table path (module docstring)."""
    return Path(table) if is_table_path(table) else TABLES_DIR / f"{table}.yaml"


def table_label(table: str) -> str:
    """A table as a file-name part: its name, or for a table file the file's stem and a
    checksum of its path (two files of one stem in different folders stay apart)."""
    if not is_table_path(table):
        return table
    return f"{Path(table).stem}-{zlib.crc32(table.encode()):08x}"


def list_tables() -> list[str]:
    """Names of every table defined under assets/tables, sorted."""
    return sorted(p.stem for p in TABLES_DIR.glob("*.yaml"))


@cache
def load_table(name: str) -> TableSpec:
    """Load a table (a name under assets/tables or a table file's path) as a validated TableSpec."""
    path = table_file(name)
    if not path.is_file():
        if is_table_path(name):
            raise ValueError(f"table file {name!r} does not exist")
        raise ValueError(f"unknown table {name!r}; allowed tables: {', '.join(list_tables())} or a table file's path")
    try:
        with open(path) as fh:
            raw = yaml.safe_load(fh)
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from e
    expected = {f.name for f in fields(TableSpec)}
    if not isinstance(raw, dict) or set(raw) != expected:
        got = set(raw) if isinstance(raw, dict) else set()
        raise ValueError(
            f"{path}: table fields must be exactly {sorted(expected)}; "
            f"missing {sorted(expected - got)}, unknown {sorted(got - expected)}"
        )
    if raw["name"] != path.stem:
        raise ValueError(f"{path}: field name is {raw['name']!r} but the file is named {path.stem!r}")
    try:
        spec = _spec_of(raw)
    except (TypeError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: a field is not of its type (numbers; size and leg_size two numbers): {e}") from e
    try:
        spec.validate()
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    return spec


def _spec_of(raw: dict) -> TableSpec:
    return TableSpec(
        name=str(raw["name"]),
        kind=str(raw["kind"]),
        size=(float(raw["size"][0]), float(raw["size"][1])),
        thickness=float(raw["thickness"]),
        top_mass=float(raw["top_mass"]),
        leg_size=(float(raw["leg_size"][0]), float(raw["leg_size"][1])),
        leg_length=float(raw["leg_length"]),
        leg_inset=float(raw["leg_inset"]),
        leg_mass=float(raw["leg_mass"]),
    )
