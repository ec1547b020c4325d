"""The one domain error of the bake, and the collector of warnings reported at the end."""


class BakeError(Exception):
    """A problem the user can act on. The message is shown as it is, so it names the
    object, the setting and what to do ("Object 'Wall' has no UV layer 'PhotonLightmap';
    set UV source to Generate")."""


class BakeCancelled(BakeError):
    """The user pressed Esc (or a caller asked to stop); nothing was changed."""


class Warnings:
    """Warnings collected during a bake and reported once at the end (never printed)."""

    def __init__(self):
        self.items = []

    def add(self, message):
        if message not in self.items:
            self.items.append(message)

    def __iter__(self):
        return iter(self.items)

    def __len__(self):
        return len(self.items)
