"""A plugin (docs/extending.md): the default ``vep`` with a wider value window, registered as
the method ``vep_wide`` when the module is imported.

    vep pretrain --plugin examples/extending/vep_wide.py method=vep_wide dataset=data/toy run_dir=runs/vep_wide
"""

from vep_torchrl.pretrain import Method, get_method, register_method

vep = get_method("vep")
register_method(Method("vep_wide", vep.sampler, vep.loss, {"v_thresh": 0.2}, {**vep.loss_kwargs, "v_thresh": 0.2},
                       needs_values=True, description="the default vep with a wider value window (0.2)"), replace=True)
