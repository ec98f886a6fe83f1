"""The ``retarget`` node family: expression cloning between AAMs (DESIGN.md "Expression cloning").

    from facegraph.nodes.retarget import Retargeting
    r = Retargeting(clamp=3, gain=1).fit(source_aam, target_aam)
    target_params = r.transform(source_params)
"""

from .mapping import Retargeting, shape_params_from_landmarks

__all__ = ["Retargeting", "shape_params_from_landmarks"]
