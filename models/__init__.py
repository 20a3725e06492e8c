"""SQLAlchemy 2 typed models on one declarative base. Importing this package registers every
model on `Base.metadata` (Alembic's env.py relies on it)."""

from models.auth import ROLES, ApiToken, User
from models.base import Base
from models.camera import CAMERA_MODES, Camera, Keypoint, Registration
from models.job import JOB_STATES, Job
from models.photo import Event, Photo, Thumbnail
from models.site import SITE_KINDS, Asset, ModelKeypoint, Site

__all__ = [
    "CAMERA_MODES",
    "Event",
    "JOB_STATES",
    "Job",
    "Photo",
    "Thumbnail",
    "ROLES",
    "SITE_KINDS",
    "ApiToken",
    "Asset",
    "Base",
    "Camera",
    "Keypoint",
    "ModelKeypoint",
    "Registration",
    "Site",
    "User",
]
