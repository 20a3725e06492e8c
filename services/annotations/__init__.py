"""Anomalies pinned in 3D (DESIGN §10): marking by pixel ray or in 3D, life cycle, the
site's model mesh, and exchange as BCF 3.0, CSV and JSON."""
