"""`flask scada simulate` and `flask alarms tick` through the CLI runner."""

from __future__ import annotations

import json

from sqlalchemy import select

from app.extensions import db
from models import Asset, ScadaSample, Site


def test_simulate_switches_and_tick_evaluates(app, runner):
    with app.app_context(), db.unit_of_work() as session:
        site = Site(name="Sub", kind="substation")
        session.add_all([site, Asset(site=site, name="Q1", kind="disconnector", scada_tag="Q1")])
    result = runner.invoke(
        args=["scada", "simulate", "--steps", "2", "--period", "0", "--travel", "0.05"]
    )
    assert result.exit_code == 0, result.output
    assert "Q1: switches" in result.output
    with app.app_context():
        states = [s.state for s in db.session.scalars(select(ScadaSample).order_by(ScadaSample.id))]
    # the second action waits for the first travel to end, so both complete
    assert states[0] == "intermediate" and states.count("intermediate") == 2
    assert set(states) - {"intermediate"} <= {"open", "closed"} and len(states) == 4
    result = runner.invoke(args=["alarms", "tick"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.strip().splitlines()[-1])["assets"] == 1


def test_gateway_needs_something_to_do(runner):
    result = runner.invoke(args=["scada-gateway", "--no-tick"])
    assert result.exit_code != 0 and "nothing to do" in result.output
    result = runner.invoke(args=["scada-gateway", "--endpoint", "opc.tcp://127.0.0.1:1/"])
    assert result.exit_code != 0 and "no OPC UA nodes" in result.output
