"""Model → response dict. Kept apart so routes stay a sentence long (STYLE 4)."""

from __future__ import annotations

from typing import Any

from models import ApiToken, Asset, Camera, Site, UserSession
from services.catalog import axis_mapping_of
from services.pagination import Page
from services.sessions import is_live


def site(s: Site) -> dict[str, Any]:
    mapping = axis_mapping_of(s)
    return {
        "id": s.id,
        "name": s.name,
        "kind": s.kind,
        "description": s.description,
        "timezone": s.timezone,
        "axis_mapping": mapping.describe(),
        "axis_mapping_matrix": mapping.to_spec(),
        "created_at": s.created_at,
    }


def asset(a: Asset) -> dict[str, Any]:
    return {
        "id": a.id,
        "site_id": a.site_id,
        "name": a.name,
        "kind": a.kind,
        "scada_tag": a.scada_tag,
        "n_model_keypoints": len(a.model_keypoints),
        "created_at": a.created_at,
    }


def camera(c: Camera) -> dict[str, Any]:
    return {
        "id": c.id,
        "asset_id": c.asset_id,
        "site_id": c.asset.site_id,
        "name": c.name,
        "mode": c.mode,
        "width": c.width,
        "height": c.height,
        "device": c.device,
        "preset": c.preset,
        "intrinsics": c.intrinsics,
        "dav_threshold_px": c.dav_threshold_px,
        "n_keypoints": len(c.keypoints),
        "current_registration_id": c.current_registration_id,
        "created_at": c.created_at,
    }


def token(t: ApiToken) -> dict[str, Any]:
    return {
        "id": t.id,
        "name": t.name,
        "role": t.role,
        "prefix": t.prefix,
        "created_at": t.created_at,
        "last_used_at": t.last_used_at,
        "revoked_at": t.revoked_at,
    }


def user_session(s: UserSession) -> dict[str, Any]:
    return {
        "id": s.id,
        "created_at": s.created_at,
        "last_seen_at": s.last_seen_at,
        "expires_at": s.expires_at,
        "user_agent": s.user_agent,
        "address": s.address,
        "active": is_live(s),
        "revoked_at": s.revoked_at,
        "end_reason": s.end_reason,
    }


def page(p: Page[Any], present: Any) -> dict[str, Any]:
    return {"items": [present(item) for item in p.items], "next_cursor": p.next_cursor}
