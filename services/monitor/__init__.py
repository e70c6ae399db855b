"""The monitor (`lfi monitor`): a read-only follower of a run that draws it in Rerun.

`monitor` holds the pure logic (decoded messages to Rerun entities, batching, the
bounded drop-counting inbox, the recording and its viewer), `service` the Zenoh
wiring, `cli` the typer command. See services/monitor/monitor.py for the entity paths.
"""
