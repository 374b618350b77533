"""Readers and writers of the files gtsam-mig exchanges with other tools (above observations).

Older readers still live where they started (``observation_file``, ``sensors.rpc_readers``,
``sensors.projector_log``, ``sensors.dg_isd``); new formats go here.
"""
