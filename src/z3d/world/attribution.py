"""Attribution of the 3D models used in generated scenes (CC-BY models must be credited).

Each scene's ``meta["attribution"]`` lists the models it uses; :func:`write_attribution_file`
gathers those of every scene under an output root into one ``ATTRIBUTION.md``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

from z3d.utils.io import atomic_path
from z3d.world.furniture import CatalogItem

ATTRIBUTION_FILE = "ATTRIBUTION.md"


@dataclass(frozen=True, kw_only=True)
class AttributionRecord:
    """Credit for one model.

    Attributes:
        name: the model's display name.
        creator: who made it.
        licence: the licence statement of its collection.
        collection: where it comes from (a Sweet Home 3D collection, ``"pybullet_data"``, ...).
        item_id: the collection's identifier of the model.
    """

    name: str
    creator: str
    licence: str
    collection: str
    item_id: str

    @property
    def needs_attribution(self) -> bool:
        """Whether the licence requires crediting the creator (Creative Commons BY)."""
        text = self.licence.lower()
        return "attribution" in text or "cc-by" in text or "cc by" in text

    def to_json(self) -> dict[str, str | bool]:
        """A JSON-ready dict (with ``needs_attribution``)."""
        return {**asdict(self), "needs_attribution": self.needs_attribution}


def record_for(item: CatalogItem) -> AttributionRecord:
    """The attribution record of a catalogue item."""
    return AttributionRecord(
        name=item.name,
        creator=item.creator,
        licence=item.licence,
        collection=item.collection,
        item_id=item.item_id,
    )


def unique_records(records: Iterable[AttributionRecord]) -> list[AttributionRecord]:
    """Records without duplicates, sorted by collection then name."""
    seen = {(r.collection, r.item_id): r for r in records}
    return sorted(seen.values(), key=lambda r: (r.collection, r.name.lower(), r.item_id))


def records_from_meta(meta: dict) -> list[AttributionRecord]:
    """Parse ``meta["attribution"]`` back into records (missing or malformed entries are skipped)."""
    out = []
    for entry in meta.get("attribution", []) or []:
        if (
            isinstance(entry, dict)
            and {"name", "creator", "licence", "collection", "item_id"} <= entry.keys()
        ):
            out.append(
                AttributionRecord(
                    name=str(entry["name"]),
                    creator=str(entry["creator"]),
                    licence=str(entry["licence"]),
                    collection=str(entry["collection"]),
                    item_id=str(entry["item_id"]),
                )
            )
    return out


def render_markdown(records: Iterable[AttributionRecord]) -> str:
    """``ATTRIBUTION.md`` text: one table per collection, with each model's creator and licence."""
    records = unique_records(records)
    lines = [
        "# Attribution",
        "",
        "The scenes in this folder were rendered by `z3d world generate` from the 3D models below.",
        "Models under a Creative Commons Attribution licence are credited here as that licence requires.",
        "",
    ]
    if not records:
        lines.append("No third-party models were used (procedural geometry only).")
        return "\n".join(lines) + "\n"
    by_collection: dict[str, list[AttributionRecord]] = {}
    for record in records:
        by_collection.setdefault(record.collection, []).append(record)
    for collection, group in by_collection.items():
        licences = sorted({r.licence for r in group})
        lines += [f"## {collection}", "", f"Licence: {'; '.join(licences)}", ""]
        lines += ["| model | creator | id |", "|---|---|---|"]
        for r in group:
            cells = [c.replace("|", "\\|") for c in (r.name, r.creator or "unknown", r.item_id)]
            lines.append(f"| {cells[0]} | {cells[1]} | {cells[2]} |")
        lines.append("")
    return "\n".join(lines)


def write_attribution_file(root: Path) -> Path:
    """Collect the attribution of every scene under ``root`` into ``root/ATTRIBUTION.md``.

    Reads each scene's ``scene.json`` (``meta["attribution"]``); written atomically.

    Returns:
        The path of the written file.
    """
    from z3d.data.scene import SCENE_JSON, list_scenes

    root = Path(root)
    records: list[AttributionRecord] = []
    for scene_dir in list_scenes(root):
        try:
            meta = json.loads((scene_dir / SCENE_JSON).read_text()).get("meta", {})
        except (OSError, ValueError) as err:
            raise ValueError(f"{scene_dir / SCENE_JSON}: cannot read meta for attribution ({err})") from None
        records += records_from_meta(meta)
    path = root / ATTRIBUTION_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(render_markdown(records))
    return path
