"""Named choices shared by the configuration and the command line (one definition each)."""

from __future__ import annotations

from enum import Enum


class OdometryKind(str, Enum):
    kiss = "kiss"
    loam = "loam"
    hybrid = "hybrid"
    genz = "genz"


class RobustKernel(str, Enum):
    none = "none"
    cauchy = "cauchy"
    dcs = "dcs"


class Factorization(str, Enum):
    cholesky = "cholesky"
    qr = "qr"


class ExportFormat(str, Enum):
    g2o = "g2o"
    tum = "tum"
    kitti = "kitti"
    ply = "ply"
    pcd = "pcd"
    laz = "laz"


class Alignment(str, Enum):
    se3 = "se3"
    sim3 = "sim3"
    none = "none"
    origin = "origin"


class DeltaUnit(str, Enum):
    frames = "frames"
    m = "m"
    s = "s"


class OptimizerMethod(str, Enum):
    lm = "lm"
    dogleg = "dogleg"
    gn = "gn"


class G2oInformation(str, Enum):
    """How a g2o edge's information matrix is read: ``full`` as written (refused unless positive
    definite); ``blocks`` its translation and rotation blocks alone, the cross terms dropped, as
    SE-Sync reads its benchmark graphs."""

    full = "full"
    blocks = "blocks"


class Initialization(str, Enum):
    """Where a pose-graph optimisation starts: ``auto`` = chordal, and the given guess too when
    it starts below where chordal ended (then the lower of both ends); ``file`` = the given
    guess (a g2o file's vertices, the mapping run's iSAM2 estimate); ``chordal`` = chordal
    rotation averaging, then the translations; ``shonan`` = Shonan averaging's rotations,
    certified when they are globally optimal, then the translations."""

    auto = "auto"
    file = "file"
    chordal = "chordal"
    shonan = "shonan"


class LidarBeams(str, Enum):
    """Beam counts of the simulator's spinning lidar models."""

    b16 = "16"
    b32 = "32"
    b64 = "64"
