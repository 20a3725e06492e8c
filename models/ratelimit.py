"""Rate-limit counters shared by every process (services/ratelimit.py): one row per limit
key and fixed window, so gunicorn's workers count one sign-in limit together."""

from __future__ import annotations

from sqlalchemy import Float, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from models.base import Base


class RateLimitCounter(Base):
    __tablename__ = "rate_limit_counters"

    key: Mapped[str] = mapped_column(String(255), primary_key=True)
    count: Mapped[int] = mapped_column(Integer, nullable=False)
    # Epoch seconds, as the `limits` package reports expiries; the window ends here.
    expiry: Mapped[float] = mapped_column(Float, nullable=False, index=True)
