"""Drive a DrivingAgent stack from Python.

    from drivingagent import Contract, Client
    contract = Contract.from_stack("stack.ron")      # runs `drivingagent describe --json`
    with Client(contract) as client:
        client.wait_ready()                          # `drivingagent run stack.ron --source iceoryx`
        client.publish({"bev": bev, ...}, frame_id=0, event_time_ns=0, first_of_scene=True)
        control = client.wait_control(0)             # control.values, control.fallback
        client.end()
"""

from .client import Client, ClientError, Control, FrameError
from .contract import Contract, ContractError, TensorSpec, find_executable

__all__ = ["Client", "ClientError", "Contract", "ContractError", "Control", "FrameError", "TensorSpec", "find_executable"]
