"""SQLAlchemy 2 typed models on one declarative base. Importing this package registers every
model on `Base.metadata` (Alembic's env.py relies on it)."""

from models.alarm import ALARM_CONDITIONS, ALARM_PRIORITIES, Alarm, AlarmCondition, AlarmEvent
from models.annotation import (
    ANNOTATION_SEVERITIES,
    ANNOTATION_STATUSES,
    ANNOTATION_SURFACES,
    Annotation,
    AnnotationChange,
    AnnotationComment,
    AnnotationPhoto,
    SiteModel,
)
from models.auth import ROLES, ApiToken, User, UserSession
from models.base import Base
from models.camera import CAMERA_MODES, Camera, Keypoint, Registration
from models.inference import SWITCH_STATES, InferredState
from models.inspection import (
    POINT_CLOUD_STATES,
    CameraResponse,
    CylinderFit,
    DenseReconstruction,
    HdrSet,
    PointCloud,
    Rig,
    RigCamera,
    RigCapture,
    RigCapturePhoto,
)
from models.job import JOB_STATES, Job, Lease
from models.localization import DeviceAlignment, Trajectory, TrajectoryFrame
from models.photo import Event, Photo, Thumbnail
from models.ratelimit import RateLimitCounter
from models.scada import (
    SCADA_QUALITIES,
    SCADA_STATES,
    ScadaIec104Link,
    ScadaPoint,
    ScadaRejection,
    ScadaSample,
)
from models.site import SITE_KINDS, Asset, ModelKeypoint, Site
from models.tour import TOUR_STATES, Tour, TourStation

__all__ = [
    "ANNOTATION_SEVERITIES",
    "ANNOTATION_STATUSES",
    "ANNOTATION_SURFACES",
    "Annotation",
    "AnnotationChange",
    "AnnotationComment",
    "AnnotationPhoto",
    "SiteModel",
    "ALARM_CONDITIONS",
    "ALARM_PRIORITIES",
    "Alarm",
    "AlarmCondition",
    "AlarmEvent",
    "SCADA_QUALITIES",
    "SCADA_STATES",
    "ScadaIec104Link",
    "ScadaPoint",
    "ScadaRejection",
    "ScadaSample",
    "CAMERA_MODES",
    "DeviceAlignment",
    "Trajectory",
    "TrajectoryFrame",
    "Event",
    "InferredState",
    "SWITCH_STATES",
    "JOB_STATES",
    "Job",
    "Lease",
    "Photo",
    "Thumbnail",
    "RateLimitCounter",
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
    "UserSession",
    "POINT_CLOUD_STATES",
    "CameraResponse",
    "CylinderFit",
    "HdrSet",
    "PointCloud",
    "Rig",
    "RigCamera",
    "RigCapture",
    "RigCapturePhoto",
    "DenseReconstruction",
    "TOUR_STATES",
    "Tour",
    "TourStation",
]
