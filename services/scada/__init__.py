"""SCADA feeds behind one interface (services/scada/sources.py) writing through one ingest
service (services/scada/ingest.py); value mapping in services/scada/values.py."""

from services.scada.ingest import BatchResult, Problem, Reading, ScadaLimits, ingest_batch
from services.scada.report import scada_report

__all__ = ["BatchResult", "Problem", "Reading", "ScadaLimits", "ingest_batch", "scada_report"]
