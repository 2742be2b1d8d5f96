"""The oracle segmenter: the simulator's ground truth as if it were a prediction."""
from __future__ import annotations

from ..errors import InputError
from ..types import InstanceMasks, RGBDFrame


class OracleSegmenter:
    """Ground-truth masks from `frame.instances`, classes from `frame.objects`.

    Instance ids are kept as recorded (so they match objects.json); ids that cover no
    pixel are absent; an id without an objects.json entry is labelled "object".
    """

    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        if frame.instances is None:
            raise InputError(f"{frame.name or 'frame'}: the oracle segmenter needs ground truth "
                             "(instances.png) and this scene has none")
        labels = {o.instance_id: o.label for o in frame.objects}
        return InstanceMasks.from_id_image(frame.instances, labels)
