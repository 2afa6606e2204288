"""The experiments end to end: stages that drive the teacher, the trainers and the evaluation
together (`softnav train encoder`, `softnav reproduce`) and the report of a reproduction. Only
this package and the CLI import from both `train` and `evaluate`."""
