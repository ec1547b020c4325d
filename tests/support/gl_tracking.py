"""Count the GL objects a pass creates through the shared moderngl context, so leak tests
can check that every one was released."""

NAMES = ("texture", "framebuffer", "program", "vertex_array", "buffer", "renderbuffer",
         "sampler", "detect_framebuffer")


def track(ctx, monkeypatch, names=NAMES):
    """Wrap ctx's factory methods ``names``; returns the list every new object joins."""
    created = []
    for name in names:
        original = getattr(ctx, name)

        def tracked(*args, _original=original, **kwargs):
            obj = _original(*args, **kwargs)
            created.append(obj)
            return obj
        monkeypatch.setattr(ctx, name, tracked)
    return created
