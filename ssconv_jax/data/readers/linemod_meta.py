"""Facts about the LineMOD objects used by readers, metrics and result tables."""

from __future__ import annotations

#: LineMOD object names by id (BOP ``lm`` numbering).
LINEMOD_NAMES: dict[int, str] = {
    1: "ape",
    2: "benchvise",
    3: "bowl",
    4: "camera",
    5: "can",
    6: "cat",
    7: "cup",
    8: "driller",
    9: "duck",
    10: "eggbox",
    11: "glue",
    12: "holepuncher",
    13: "iron",
    14: "lamp",
    15: "phone",
}

#: The 13-object protocol (drops bowl and cup).
LINEMOD_13: tuple[int, ...] = (1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15)

#: Objects scored with ADD-S in the LineMOD protocol.
LINEMOD_SYMMETRIC: frozenset[int] = frozenset({10, 11})

#: Model diameters in millimetres (the 13-object protocol).
LINEMOD_DIAMETERS_MM: dict[int, float] = {
    1: 102.10,
    2: 247.51,
    4: 172.49,
    5: 201.40,
    6: 154.55,
    8: 261.47,
    9: 109.00,
    10: 164.63,
    11: 175.89,
    12: 145.54,
    13: 278.08,
    14: 282.60,
    15: 212.36,
}

#: LineMOD (Kinect) intrinsics at 640 x 480: fx, fy, cx, cy.
LINEMOD_INTRINSICS: tuple[float, float, float, float] = (572.4114, 573.57043, 325.2611, 242.04899)
LINEMOD_IMAGE_SIZE: tuple[int, int] = (640, 480)


def is_linemod_models(models_info: dict) -> bool:
    """Whether a ``models_info`` ({obj_id: {"diameter": mm, ...}}) describes LineMOD's models:
    every id is a LineMOD id and the diameters of the 13-protocol objects among them are
    LineMOD's (within 1 %). A dataset merely named like LineMOD (e.g. our synthetic objects
    written to a folder ``lm``) is not."""
    known = [o for o in models_info if o in LINEMOD_DIAMETERS_MM]
    return (bool(known) and all(o in LINEMOD_NAMES for o in models_info)
            and all(abs(float(models_info[o]["diameter"]) - LINEMOD_DIAMETERS_MM[o])
                    <= 0.01 * LINEMOD_DIAMETERS_MM[o] for o in known))
