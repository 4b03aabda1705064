"""ROS 1 message and service types, built at run time with genpy (no catkin, no ROS build).

The definitions are the text of the ``.msg``/``.srv`` files; ROS 1 identifies a type by the MD5
of that text (comments stripped, dependencies replaced by their MD5), not by its name, so a type
built here under any package name talks to a node built from the same definition elsewhere.

swarmd's own types (package ``swarmd_msgs`` by default):

``ConsensusGamma`` (the thesis's figure 3.3, MD5 784fcd3ba0928e6ec15ab9e6dc6f431d)::

    Header header
    string owner
    float64 gamma

``SwarmdGamma`` (swarmd's richer sample; swarmd prefers it when a drone sends both)::

    Header header        # stamp: the sender's send time (its daemon clock, wall time)
    string owner         # the sending drone's id
    string mission       # mission id
    uint64 epoch         # the sender's boot epoch (ns); a restart raises it
    uint64 seq           # sequence number within the epoch
    float64 gamma        # virtual time, s
    float64 gamma_dot    # its rate
    uint8 mode           # 0 idle, 1 trajectory, 2 consensus
    uint8[] frame        # the swarmd wire frame these fields came from (it may carry an HMAC
                         # tag); swarmd decodes this, ROS tools read the fields above

``ConsensusCommand`` (the thesis's figure 3.2): request ``bool cmd`` (true starts, false stops);
response ``bool success``, ``uint8 exit_code`` with SUCCESS=0, ESCALATION=1, ALREADY_DONE=2,
FAILURE=3.

Also the few standard and mavros types swarmd uses (definitions as in their packages):
std_msgs/Header, geometry_msgs/{Point, Quaternion, Pose, PoseStamped, Vector3, Twist,
TwistStamped},
mavros_msgs/{PositionTarget, State}, mavros_msgs/{CommandBool, SetMode} (services).

This module imports only genpy and genmsg (never swarmd), so :func:`write_python_package` can
copy it into a plain Python package that Debian's ``rosservice``/``rostopic`` import::

    python -m swarmd.rosmsg DIR     # then: PYTHONPATH=DIR rosservice call /drone1/consensus true
"""

from __future__ import annotations

import functools
import hashlib
import sys
from pathlib import Path
from typing import Any

SEPARATOR = "\n" + "=" * 80 + "\n"

HEADER = "uint32 seq\ntime stamp\nstring frame_id\n"

MSGS: dict[str, str] = {
    "std_msgs/Header": HEADER,
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
    "swarmd_msgs/ConsensusGamma": "Header header\nstring owner\nfloat64 gamma\n",
    "swarmd_msgs/SwarmdGamma": (
        "Header header\nstring owner\nstring mission\nuint64 epoch\nuint64 seq\n"
        "float64 gamma\nfloat64 gamma_dot\nuint8 mode\nuint8[] frame\n"
    ),
    "mavros_msgs/PositionTarget": (
        "std_msgs/Header header\n"
        "uint8 coordinate_frame\n"
        "uint8 FRAME_LOCAL_NED = 1\nuint8 FRAME_LOCAL_OFFSET_NED = 7\n"
        "uint8 FRAME_BODY_NED = 8\nuint8 FRAME_BODY_OFFSET_NED = 9\n"
        "uint16 type_mask\n"
        "uint16 IGNORE_PX = 1\nuint16 IGNORE_PY = 2\nuint16 IGNORE_PZ = 4\n"
        "uint16 IGNORE_VX = 8\nuint16 IGNORE_VY = 16\nuint16 IGNORE_VZ = 32\n"
        "uint16 IGNORE_AFX = 64\nuint16 IGNORE_AFY = 128\nuint16 IGNORE_AFZ = 256\n"
        "uint16 FORCE = 512\nuint16 IGNORE_YAW = 1024\nuint16 IGNORE_YAW_RATE = 2048\n"
        "geometry_msgs/Point position\ngeometry_msgs/Vector3 velocity\n"
        "geometry_msgs/Vector3 acceleration_or_force\nfloat32 yaw\nfloat32 yaw_rate\n"
    ),
    # mavros 0.x/1.x without manual_input; the plugin reads /mavros/state untyped (see mavros.py)
    "mavros_msgs/State": (
        "std_msgs/Header header\nbool connected\nbool armed\nbool guided\nstring mode\n"
        "uint8 system_status\n"
    ),
}

SRVS: dict[str, tuple[str, str]] = {
    "swarmd_msgs/ConsensusCommand": (
        "bool cmd\n",
        "uint8 SUCCESS = 0\nuint8 ESCALATION = 1\nuint8 ALREADY_DONE = 2\nuint8 FAILURE = 3\n"
        "bool success\nuint8 exit_code\n",
    ),
    "mavros_msgs/CommandBool": ("bool value\n", "bool success\nuint8 result\n"),
    "mavros_msgs/SetMode": (
        "uint8 MAV_MODE_PREFLIGHT = 0\nuint8 MAV_MODE_STABILIZE_DISARMED = 80\n"
        "uint8 MAV_MODE_STABILIZE_ARMED = 208\nuint8 MAV_MODE_MANUAL_DISARMED = 64\n"
        "uint8 MAV_MODE_MANUAL_ARMED = 192\nuint8 MAV_MODE_GUIDED_DISARMED = 88\n"
        "uint8 MAV_MODE_GUIDED_ARMED = 216\nuint8 MAV_MODE_AUTO_DISARMED = 92\n"
        "uint8 MAV_MODE_AUTO_ARMED = 220\nuint8 MAV_MODE_TEST_DISARMED = 66\n"
        "uint8 MAV_MODE_TEST_ARMED = 194\nuint8 base_mode\nstring custom_mode\n",
        "bool mode_sent\n",
    ),
}

KNOWN_MD5: dict[str, str] = {
    "swarmd_msgs/ConsensusGamma": "784fcd3ba0928e6ec15ab9e6dc6f431d",  # thesis figure 3.3
    "mavros_msgs/PositionTarget": "dedb0081aaf8cb20209737746bb49117",  # mavros's own
    "geometry_msgs/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "geometry_msgs/TwistStamped": "98d34b0043a2093cf9d9345ab6eef12e",
    "std_msgs/Header": "2176decaecbce78abc3b96ef049fabed",
}
"""MD5s the tests check the built types against."""


def _field_types(text: str) -> list[str]:
    """The non-builtin field types named in a .msg text (``pkg/Name`` or ``Header``)."""
    out = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or "=" in line:
            continue
        ftype = line.split()[0].split("[", 1)[0]
        if "/" in ftype or ftype == "Header":
            out.append("std_msgs/Header" if ftype == "Header" else ftype)
    return out


def _dependencies(text: str) -> list[str]:
    """Every message type ``text`` depends on, transitively, each once."""
    seen: list[str] = []
    todo = _field_types(text)
    while todo:
        t = todo.pop(0)
        if t not in seen:
            seen.append(t)
            todo.extend(_field_types(MSGS[t]))
    return seen


def concatenated(type_name: str, text: str) -> str:
    """``text`` followed by its dependencies, in the ``gendeps --cat`` form genpy reads."""
    parts = [text]
    for dep in _dependencies(text):
        parts.append(f"MSG: {dep}\n{MSGS[dep]}")
    return SEPARATOR.join(parts)


@functools.cache
def message_class(type_name: str, definition: str | None = None) -> Any:
    """The genpy class of ``type_name`` (its text from :data:`MSGS` unless ``definition``).

    A definition may be given under another name (``thesis_msgs/Gamma``): the class then has
    that ``_type`` and the same MD5. Built once per process and name.
    """
    import genpy.dynamic

    text = MSGS[type_name] if definition is None else definition
    classes = genpy.dynamic.generate_dynamic(type_name, concatenated(type_name, text))
    return classes[type_name]


def srv_md5(request: str, response: str) -> str:
    """The MD5 of a service from its request and response texts (no message-typed fields)."""
    import genmsg
    import genmsg.gentools
    import genmsg.msg_loader

    ctx = genmsg.msg_loader.MsgContext.create_default()
    spec = genmsg.msg_loader.load_srv_from_string(ctx, f"{request}---\n{response}", "x/Y")
    text = genmsg.gentools.compute_md5_text(ctx, spec.request)
    text += genmsg.gentools.compute_md5_text(ctx, spec.response)
    return hashlib.md5(text.encode()).hexdigest()


@functools.cache
def service_class(type_name: str) -> Any:
    """The service class of ``type_name`` (from :data:`SRVS`), as rospy's Service takes it."""
    request, response = SRVS[type_name]
    req_cls = message_class(type_name + "Request", request)
    resp_cls = message_class(type_name + "Response", response)
    md5 = srv_md5(request, response)
    name = type_name.rsplit("/", 1)[1]
    return type(name, (object,), {"_type": type_name, "_md5sum": md5,
                                  "_request_class": req_cls, "_response_class": resp_cls})


def write_python_package(root: str | Path, package: str = "swarmd_msgs") -> Path:
    """Write ``root/package`` (``msg`` and ``srv`` subpackages) importable by ROS 1 tools.

    ``rosservice call`` and ``rostopic echo`` look types up as ``package.srv.Name``; the
    package built here re-creates them from this module's definitions with genpy.
    """
    pkg = Path(root) / package
    (pkg / "msg").mkdir(parents=True, exist_ok=True)
    (pkg / "srv").mkdir(exist_ok=True)
    (pkg / "_defs.py").write_text(Path(__file__).read_text())
    (pkg / "__init__.py").write_text("")
    msgs = sorted(t.split("/")[1] for t in MSGS if t.startswith("swarmd_msgs/"))
    srvs = sorted(t.split("/")[1] for t in SRVS if t.startswith("swarmd_msgs/"))
    head = "from .._defs import MSGS, SRVS, message_class, service_class\n"
    (pkg / "msg" / "__init__.py").write_text(head + "".join(
        f"{n} = message_class({package + '/' + n!r}, MSGS['swarmd_msgs/{n}'])\n" for n in msgs))
    body = ""
    for n in srvs:
        full = f"{package}/{n}"
        body += (f"SRVS.setdefault({full!r}, SRVS['swarmd_msgs/{n}'])\n"
                 f"{n} = service_class({full!r})\n"
                 f"{n}Request = {n}._request_class\n{n}Response = {n}._response_class\n")
    (pkg / "srv" / "__init__.py").write_text(head + body)
    return pkg


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m swarmd.rosmsg DIR   (writes DIR/swarmd_msgs for ROS tools)")
    print(write_python_package(sys.argv[1]))
