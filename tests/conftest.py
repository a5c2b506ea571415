import os
import signal

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

# A runner that starts the suite in the background (`cmd &` in a script, nohup) hands it SIGINT ignored, and
# subprocesses inherit that: the Ctrl-C tests' children would then never see their SIGINT. Take the default
# back (exec turns a Python handler into SIG_DFL in the children, which then raise KeyboardInterrupt).
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
