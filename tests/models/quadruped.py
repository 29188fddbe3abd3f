"""A planar quadruped standing on four point contacts: the legged-robot test model.

Conventions: N is the inertial frame, z up, gravity ``g`` along -N.z; the robot moves in the
x-z plane. The floating base is three joints of the ground (minimal coordinates): ``x`` slides
a massless frame along N.x, ``z`` a second massless frame along its z, and ``pitch`` turns the
trunk about y at that frame's origin (the trunk's mass centre). Four legs (front left and right
at ``+a`` along the trunk's x, hind left and right at ``-a``; in the plane the left and right
legs of a pair hang from the same hip): each a thigh of length ``l1`` turning by ``hip_<leg>``
about the trunk's y axis and a shank of length ``l2`` turning by ``knee_<leg>`` about the thigh's
y axis, both pointing down (-z of their frames) at zero angles, with their mass centres at
mid-length. Each foot (the shank's end) is a point contact holding the x and z components
(multipliers ``foot_<leg>_x``, ``foot_<leg>_z``: the ground's force on the shank). The eight leg
joints carry torques ``tau_hip_<leg>``, ``tau_knee_<leg>``; the base joints none.
Outputs: the mass centre (``com``: x, z) and the feet (``feet``: x, z per leg). Partition: the
trunk's pose ``x, z, pitch`` controlled, the leg angles eliminated.
"""

from __future__ import annotations

from derive.model import GROUND, Model, Partition, T

LEGS = ("fl", "fr", "hl", "hr")  # front left, front right, hind left, hind right
HIP_SIDE = {"fl": 1, "fr": 1, "hl": -1, "hr": -1}  # hip at +a or -a along the trunk


def build(contacts: bool = True) -> Model:
    """The quadruped's description (parameters with defaults of a 20 kg robot); without
    ``contacts`` it flies (named ``quadruped_free``)."""
    md = Model("quadruped" if contacts else "quadruped_free",
               f"planar quadruped {'on four point contacts' if contacts else 'in flight'} (floating base x, z, pitch)")
    g = md.parameter("g", 9.81, "m/s^2", "gravity (along -N.z)", domain="positive")
    mb = md.parameter("m_trunk", 12.0, "kg", "trunk mass", domain="positive")
    a = md.parameter("a", 0.3, "m", "hip offset from the trunk's mass centre along its x", domain="positive")
    w = md.parameter("w", 0.25, "m", "trunk width and height (the box's inertia)", domain="positive")
    l1 = md.parameter("l1", 0.25, "m", "thigh length", domain="positive")
    l2 = md.parameter("l2", 0.25, "m", "shank length", domain="positive")
    m1 = md.parameter("m1", 1.2, "kg", "thigh mass", domain="positive")
    m2 = md.parameter("m2", 0.5, "kg", "shank mass", domain="positive")
    r = md.parameter("r", 0.03, "m", "leg link radius (the rods' inertia)", domain="positive")
    x, z, pitch = md.coordinates("x z pitch")
    legs = {leg: md.coordinates(f"hip_{leg} knee_{leg}") for leg in LEGS}
    N, O = md.inertial_frame("N")
    md.gravity(-g * N.z)
    FX, OX = md.prismatic("x", GROUND, "slide_x", N, O, N.x, x, actuated=False)
    md.body("slide_x", OX, FX, 0)  # massless frames between the base joints
    FZ, OZ = md.prismatic("z", "slide_x", "slide_z", FX, OX, FX.z, z, actuated=False)
    md.body("slide_z", OZ, FZ, 0)
    B = md.revolute("pitch", "slide_z", "trunk", FZ, OZ, FZ.y, pitch, actuated=False)
    side = 2 * a  # the trunk is a box 2a long, w wide and high
    md.body("trunk", OZ, B, mb, ixx=mb * 2 * w**2 / 12, iyy=mb * (side**2 + w**2) / 12, izz=mb * (side**2 + w**2) / 12)

    def rod(name: str, frame, top, mass, length):
        centre = top.locatenew(f"G_{name}", -length / 2 * frame.z)
        across = mass * (3 * r**2 + length**2) / 12
        md.body(name, centre, frame, mass, ixx=across, iyy=across, izz=mass * r**2 / 2)
        return top.locatenew(f"end_{name}", -length * frame.z)

    feet = {}
    centres = [(mb, OZ)]
    for leg, (hip, knee) in legs.items():
        H = OZ.locatenew(f"hip_{leg}", HIP_SIDE[leg] * a * B.x)
        TH = md.revolute(f"hip_{leg}", "trunk", f"thigh_{leg}", B, H, B.y, hip)
        K = rod(f"thigh_{leg}", TH, H, m1, l1)
        SH = md.revolute(f"knee_{leg}", f"thigh_{leg}", f"shank_{leg}", TH, K, TH.y, knee)
        feet[leg] = rod(f"shank_{leg}", SH, K, m2, l2)
        centres += [(m1, md.body_named(f"thigh_{leg}").masscenter), (m2, md.body_named(f"shank_{leg}").masscenter)]
        if contacts:
            md.contact(f"foot_{leg}", feet[leg], f"shank_{leg}")
    if contacts:
        md.independent_speeds = [x.diff(T), z.diff(T), pitch.diff(T)]
    total = sum(m for m, _ in centres)
    for k, e in (("x", N.x), ("z", N.z)):
        md.output(f"com_{k}", sum(m * pt.pos_from(O).dot(e) for m, pt in centres) / total, group="com")
    for leg, foot in feet.items():
        for k, e in (("x", N.x), ("z", N.z)):
            md.output(f"foot_{leg}_{k}", foot.pos_from(O).dot(e), group="feet")
    md.partition = Partition([x, z, pitch], [c for leg in LEGS for c in legs[leg]])  # the trunk's pose controlled
    return md


def standing(hip: float = 0.6, knee: float = -1.1) -> list[float]:
    """A crouched stance: trunk 0.1 m forward, pitched slightly nose down; each leg's hip and knee
    angles a little different so no symmetry hides an error."""
    q = [0.1, 0.4, 0.05]
    for k, _leg in enumerate(LEGS):
        q += [hip * (1 + 0.1 * k) * (-1) ** k, knee * (1 - 0.05 * k) * (-1) ** k]
    return q
