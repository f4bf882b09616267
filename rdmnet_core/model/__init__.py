"""RDMNet network modules (torch). Import the sub-modules directly, e.g. ``from rdmnet_core.model.backbone import
Encoder``; this package file stays free of imports so that ``import rdmnet_core.model.config`` needs no torch."""
