"""4D body association (Zhang et al., CVPR 2020): 2D detections of all views -> tracked 3D skeletons.

Public API::

    from appliance.association import Associator, AssociationConfig, Person3D
"""

from appliance.association.associator import Associator, Person3D
from appliance.association.config import AssociationConfig

__all__ = ["Associator", "AssociationConfig", "Person3D"]
