"""The grinding contact model lives in hil_core.contact (the controller's law needs it too); re-exported
here for the plant's side."""

from hil_core.contact import ContactParams

__all__ = ["ContactParams"]
