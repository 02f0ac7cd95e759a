"""The run-config layout of runs saved before the composed model configs (commit f2d6062): the
pose network was one flat config. Written out here by hand (nothing imported from ssconv_jax),
field for field as ``InstancePoseConfig`` then had them, to test that such run folders load."""

#: the flat model fields of that layout that now live in the encoder part
ENCODER_FIELDS = ("backbone", "variant", "voxel_size", "grid", "n_points", "input_capacity",
                  "level_capacities", "interpolation", "dropout", "bn_momentum", "dataflow")


def old_model_dict(model: dict) -> dict:
    """A current ``model`` dict (encoder / head / steering parts) in the old flat layout:
    ``head`` a string, ``head_hidden``, ``two_stage``, ``steer_levels``, ``steer_capacities``,
    ``dilate_capacities``, ``n_iter`` (fields added since, which the old layout lacks, are left
    out: they load with their defaults)."""
    enc, head, steer = model["encoder"], model["head"], model["steering"]
    old = {"object_ids": model["object_ids"]}
    old.update({k: enc[k] for k in ENCODER_FIELDS})
    old.update(head=head["kind"], head_hidden=head["hidden"], two_stage=steer is not None,
               steer_levels=(steer or {}).get("levels"),
               steer_capacities=(steer or {}).get("capacities"),
               dilate_capacities=(steer or {}).get("dilate_capacities"),
               n_iter=(steer or {}).get("n_iter", 1))
    return old
