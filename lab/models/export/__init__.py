"""ONNX export of the appliance's networks (export environment only: torch, onnx, onnxruntime).

- :mod:`xfeat`: ``gangue models export``, the published XFeat (and the package's files) into one models folder;
- :mod:`lighterglue`: its LighterGlue graphs (published, shallow, fine-tuned);
- :mod:`spsg`: ``gangue models export-spsg``, SuperPoint + SuperGlue checkpoints trained or converted here;
- :mod:`common`: the ONNX export call, the parity check and the manifest, shared by all three.

Importing this package imports no torch (each export imports it when run).
"""

from __future__ import annotations

from lab.models.export.common import DEFAULT_OPSET
from lab.models.export.lighterglue import finetuned_checkpoints
from lab.models.export.spsg import export_spsg, load_networks
from lab.models.export.xfeat import export_models

__all__ = ["DEFAULT_OPSET", "export_models", "export_spsg", "finetuned_checkpoints", "load_networks"]
