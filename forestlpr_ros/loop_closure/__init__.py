"""Loop closures from descriptors: candidate policy, geometric verification, the detector."""

from forestlpr_ros.loop_closure.policy import CandidatePolicy, PolicyDecision
from forestlpr_ros.loop_closure.types import LoopClosure

# Verification pulls in open3d and the detector torch and the model: each is imported only
# when asked for, so the record (forestlpr_ros.ros.messages, lpr_node's start-up checks)
# stays light.
_LAZY = {
    'GeometricVerifier': 'verification',
    'SubmapGeometry': 'verification',
    'VerificationResult': 'verification',
    'LoopClosureDetector': 'detector',
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f'{__name__}.{_LAZY[name]}'), name)
    raise AttributeError(name)


__all__ = [
    'CandidatePolicy',
    'GeometricVerifier',
    'LoopClosure',
    'LoopClosureDetector',
    'PolicyDecision',
    'SubmapGeometry',
    'VerificationResult',
]
