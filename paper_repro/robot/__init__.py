"""The robot layer: the MuJoCo tasks, scripted demonstrations, encoder pretraining and
frozen features (imports only ``core``)."""
