"""A site's IEC 60870-5-104 links (models.ScadaIec104Link): create, change, delete, list,
and the gateway's view of them. The API validates shapes and ranges; here, what needs the
database: every tag is an asset of the link's site, each (common address, IOA) and each tag
is mapped once, and no two links share a host and port."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Asset, ScadaIec104Link
from models.base import utcnow
from services.catalog import get_row, get_site
from services.errors import Conflict, InvalidInput, NotFound
from services.scada.iec104 import Iec104Point


def _check_points(session: Session, site_id: int, points: list[dict[str, Any]]) -> None:
    if not points:
        raise InvalidInput("a link maps at least one double point", field="points")
    tags = set(
        session.scalars(
            select(Asset.scada_tag).where(Asset.site_id == site_id, Asset.scada_tag.is_not(None))
        )
    )
    addresses: dict[tuple[int, int], int] = {}
    seen_tags: dict[str, int] = {}
    for i, p in enumerate(points):
        key = (p["common_address"], p["ioa"])
        if key in addresses:
            raise InvalidInput(
                f"common address {key[0]} IOA {key[1]} is mapped twice "
                f"(points[{addresses[key]}] and points[{i}])",
                field=f"points[{i}].ioa",
            )
        addresses[key] = i
        if p["tag"] not in tags:
            raise InvalidInput(
                f"no asset of site {site_id} has the scada_tag {p['tag']!r}",
                field=f"points[{i}].tag",
            )
        if p["tag"] in seen_tags:
            raise InvalidInput(
                f"tag {p['tag']!r} is mapped twice (points[{seen_tags[p['tag']]}] and points[{i}])",
                field=f"points[{i}].tag",
            )
        seen_tags[p["tag"]] = i


def _check_endpoint(session: Session, host: str, port: int, link_id: int | None) -> None:
    other = session.scalar(
        select(ScadaIec104Link.id).where(ScadaIec104Link.host == host, ScadaIec104Link.port == port)
    )
    if other is not None and other != link_id:
        raise Conflict(f"link {other} already connects to {host}:{port}", field="port")


def get_link(session: Session, link_id: int) -> ScadaIec104Link:
    link = get_row(session, ScadaIec104Link, link_id)
    if link is None:
        raise NotFound(f"IEC 104 link {link_id} does not exist")
    return link


def create_link(
    session: Session,
    site_id: int,
    *,
    host: str,
    port: int,
    points: list[dict[str, Any]],
    enabled: bool = True,
) -> ScadaIec104Link:
    get_site(session, site_id)
    _check_endpoint(session, host, port, None)
    _check_points(session, site_id, points)
    now = utcnow()
    link = ScadaIec104Link(
        site_id=site_id,
        host=host,
        port=port,
        points=points,
        enabled=enabled,
        created_at=now,
        updated_at=now,
    )
    session.add(link)
    session.flush()
    return link


def replace_link(
    session: Session,
    link_id: int,
    *,
    host: str,
    port: int,
    points: list[dict[str, Any]],
    enabled: bool = True,
) -> ScadaIec104Link:
    link = get_link(session, link_id)
    _check_endpoint(session, host, port, link.id)
    _check_points(session, link.site_id, points)
    link.host, link.port, link.points, link.enabled = host, port, points, enabled
    link.updated_at = utcnow()
    session.flush()
    return link


def delete_link(session: Session, link_id: int) -> None:
    session.delete(get_link(session, link_id))
    session.flush()


def site_links(session: Session, site_id: int) -> list[ScadaIec104Link]:
    get_site(session, site_id)
    return list(
        session.scalars(
            select(ScadaIec104Link)
            .where(ScadaIec104Link.site_id == site_id)
            .order_by(ScadaIec104Link.id)
        )
    )


def enabled_links(
    session: Session, site_ids: list[int] | None = None
) -> list[tuple[str, int, list[Iec104Point]]]:
    """What the gateway connects to: (host, port, points) of every enabled link."""
    stmt = select(ScadaIec104Link).where(ScadaIec104Link.enabled.is_(True))
    if site_ids:
        stmt = stmt.where(ScadaIec104Link.site_id.in_(site_ids))
    out = []
    for link in session.scalars(stmt.order_by(ScadaIec104Link.id)):
        points = [
            Iec104Point(int(p["common_address"]), int(p["ioa"]), str(p["tag"])) for p in link.points
        ]
        out.append((link.host, link.port, points))
    return out


def link_dict(link: ScadaIec104Link) -> dict[str, Any]:
    return {
        "id": link.id,
        "site_id": link.site_id,
        "host": link.host,
        "port": link.port,
        "points": link.points,
        "enabled": link.enabled,
        "created_at": link.created_at,
        "updated_at": link.updated_at,
    }
