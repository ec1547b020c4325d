"""The one place that creates the OpenGL context (moderngl, headless).

Linux uses EGL (works without a display, on Mesa's llvmpipe or a GPU driver); Windows
and macOS have no EGL, so there the platform's default backend is used. Where no context
can be made, ``get_context()`` returns ``None`` and ``failure_reason()`` says why; callers
fall back to the numpy reference of their pass and warn once. ``shader(name)`` reads the
GLSL source of a pass (the ``.glsl`` files beside this module).
"""
import pathlib
import sys

_context = None
_failure = None
_tried = False

# Set to True by tests (and by users through the environment variable
# PHOTON_GATHER_NO_GL=1) to exercise the numpy fallback as if no context could be made.
import os

FORCE_NO_GL = os.environ.get("PHOTON_GATHER_NO_GL", "") not in ("", "0")


_HERE = pathlib.Path(__file__).resolve().parent


def shader(name):
    """The GLSL source of ``name``, a shader file of this package."""
    return (_HERE / name).read_text(encoding="utf-8")


def _backends():
    if sys.platform.startswith("linux"):
        return ("egl", None)
    return (None,)


def get_context():
    """Return the shared moderngl context, or None where none can be made."""
    global _context, _failure, _tried
    if FORCE_NO_GL:
        _failure = "OpenGL disabled (PHOTON_GATHER_NO_GL is set)"
        return None
    if _context is not None:
        return _context
    if _tried:
        return None
    _tried = True
    try:
        import moderngl
    except ImportError as exc:  # the wheel is missing: say so, fall back
        _failure = f"moderngl is not installed ({exc})"
        return None
    errors = []
    for backend in _backends():
        try:
            kwargs = {"require": 330}
            if backend:
                kwargs["backend"] = backend
            _context = moderngl.create_standalone_context(**kwargs)
            return _context
        except Exception as exc:  # noqa: BLE001 - any driver failure means "no GL"
            errors.append(f"{backend or 'default'}: {exc}")
    _failure = "no OpenGL 3.3 context could be created (" + "; ".join(errors) + ")"
    return None


def bind_default_framebuffer(ctx):
    """Bind framebuffer 0. moderngl re-binds "the last framebuffer used" after creating
    one; if that one was released meanwhile, the re-bind raises GL_INVALID_OPERATION (or
    an InvalidObject error). So every pass binds 0 before creating its targets and before
    releasing them, and the shared context never holds a dangling binding."""
    default = ctx.detect_framebuffer(0)
    default.use()
    default.release()  # name 0 is never deleted; this only drops the wrapper


def failure_reason():
    """Why get_context() returned None (empty string while a context exists)."""
    return _failure or ""


def set_forced_no_gl(value):
    """Tests: pretend no context can be made (True) or restore normal behaviour."""
    global FORCE_NO_GL
    FORCE_NO_GL = bool(value)


def release():
    """Release the shared context (tests that check for leaks, add-on unregister)."""
    global _context, _tried, _failure
    if _context is not None:
        _context.release()
    _context = None
    _tried = False
    _failure = None
