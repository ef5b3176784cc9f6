"""Scene identity: which runs may be compared at all.

Runs must share the scene name, the packing (SHA-256 of its file) and the load path
(``[loading]`` except ``max_stages``, which only truncates the path). Engine tables
(``[gem]``, ``[yade]``, ``[liggghts]``) are the methods' settings and may differ.
Differences in the contact law or boundary rule (e.g. ``--set contact.kn=…``) are allowed
but reported as *model differences*: such a comparison measures the model change, not
only the methods.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from gem.core.constants import ENGINES
from gem.core.errors import BadInput
from gem.core.rundir import Run

ENGINE_TABLES = ENGINES  # scene tables holding one engine's settings


def _packing_digest(meta: dict) -> str | None:
    for key in ("packing_sha256",):
        if meta.get(key):
            return str(meta[key])
    pk = (meta.get("scene") or {}).get("packing") or {}
    if pk.get("sha256"):
        return str(pk["sha256"])
    p = pk.get("resolved_path")
    if p and Path(p).is_file():
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return None


def scene_identity(meta: dict) -> dict:
    """The part of meta["scene"] two runs must share: name and load path (minus max_stages)."""
    scene = meta.get("scene") or {}
    loading = dict(scene.get("loading") or {})
    loading.pop("max_stages", None)
    if loading.get("path") != "constant_p":
        loading.pop("mu_sigma", None)  # ignored by the other paths
    return {"name": scene.get("name", meta.get("scene_name")), "loading": loading}


def model_differences(meta: dict, ref_meta: dict) -> list[str]:
    """Scene keys outside the identity and the engine tables that differ (contact law,
    boundary…)."""
    a, b = meta.get("scene") or {}, ref_meta.get("scene") or {}
    out = []
    for sec in sorted(set(a) | set(b)):
        if sec in ENGINE_TABLES or sec in ("name", "description", "loading", "packing"):
            continue
        va, vb = a.get(sec), b.get(sec)
        if isinstance(va, dict) or isinstance(vb, dict):
            va, vb = va or {}, vb or {}
            for k in sorted(set(va) | set(vb)):
                if va.get(k) != vb.get(k):
                    out.append(f"{sec}.{k} = {va.get(k)!r} (reference {vb.get(k)!r})")
        elif va != vb:
            out.append(f"{sec} = {va!r} (reference {vb!r})")
    return out


def check_comparable(runs: list[Run], reference: Run) -> list[str]:
    """Refuse (BadInput) runs of another scene or packing; return warnings."""
    warnings = []
    ref_id, ref_pk = scene_identity(reference.meta), _packing_digest(reference.meta)
    for r in runs:
        if r is reference:
            continue
        ident = scene_identity(r.meta)
        if ident["name"] != ref_id["name"]:
            raise BadInput(
                f"run of scene {ident['name']!r} cannot be compared with reference "
                f"{reference.path} "
                f"of scene {ref_id['name']!r}",
                file=r.path,
                key="meta.scene.name",
                value=ident["name"],
            )
        if ident["loading"] != ref_id["loading"]:
            diff = {
                k: (ident["loading"].get(k), ref_id["loading"].get(k))
                for k in set(ident["loading"]) | set(ref_id["loading"])
                if ident["loading"].get(k) != ref_id["loading"].get(k)
            }
            k = sorted(diff)[0]
            raise BadInput(
                f"different load path than reference {reference.path} "
                f"({', '.join(f'{kk}: {v[0]!r} vs {v[1]!r}' for kk, v in sorted(diff.items()))})",
                file=r.path,
                key=f"meta.scene.loading.{k}",
                value=diff[k][0],
            )
        pk = _packing_digest(r.meta)
        if pk is not None and ref_pk is not None:
            if pk != ref_pk:
                raise BadInput(
                    f"different packing than reference {reference.path} (sha256 {pk[:12]}… vs "
                    f"{ref_pk[:12]}…)",
                    file=r.path,
                    key="meta.scene.packing",
                    value=(r.meta.get("scene") or {}).get("packing", {}).get("file"),
                )
        else:
            fa = ((r.meta.get("scene") or {}).get("packing") or {}).get("file")
            fb = ((reference.meta.get("scene") or {}).get("packing") or {}).get("file")
            if fa != fb:
                raise BadInput(
                    f"different packing file than reference {reference.path} ({fa!r} vs {fb!r}) "
                    "and no "
                    "packing hash to prove they are the same",
                    file=r.path,
                    key="meta.scene.packing.file",
                    value=fa,
                )
            warnings.append(
                f"{r.path}: packing file not found and no packing hash in meta.json — "
                "packing identity checked by file name only"
            )
    return warnings
