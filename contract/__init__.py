"""gammapilot's shared contract: pose math, the observation/action spec, the wire format.

Every other package imports this one; it depends on numpy and safetensors only.
"""

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import PolicySpec, validate_observation

__all__ = ["ContractError", "ErrorCode", "PolicySpec", "validate_observation"]
