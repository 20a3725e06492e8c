"""Rows the issue-15 inspection pages need, for the tests that visit every admin page."""

from __future__ import annotations

from typing import Any


def inspection_ids(session: Any, storage: Any, site_id: int) -> dict[str, int]:
    """A small processed tunnel cloud (the cloud page's map and three.js view), a
    trajectory (issue 15 pages) and a tour (issue 16: its viewer page; not built)."""
    import hashlib
    import tempfile
    from pathlib import Path

    from models import Tour, Trajectory
    from services.inspection import point_clouds, point_io
    from services.inspection.synthetic import make_tunnel

    t = make_tunnel(6000, length_m=15.0, seed=1, defects=())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.ply"
        point_io.write_ply(path, t.points)
        data = path.read_bytes()
        pc, _ = point_clouds.create_point_cloud(
            session, storage, None, site_id, path, size=len(data),
            sha256=hashlib.sha256(data).hexdigest(), params={"axis": "straight"},
        )  # fmt: skip
    point_clouds.process_point_cloud(session, storage, pc.id)
    traj = Trajectory(name="walk", storage_key="trajectories/0/upload.zip", n_frames=1, params={})
    session.add(traj)
    tour = Tour(site_id=site_id, name="walk", status="queued", capture_ids=[], params={})
    session.add(tour)
    session.flush()
    return {"point_cloud_id": pc.id, "trajectory_id": traj.id, "tour_id": tour.id}
