"""Skeleton -> bone segments -> per-bone seed voxels inside the solid."""

from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from worker.asset import Skeleton
from worker.geometry import distance_to_segments, expand_runs

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

LEAF_LENGTH_RATIO = 1.0
"""A true leaf's segment, as a fraction of its parent's segment length."""
SAMPLES_PER_VOXEL = 4
"""Points per voxel length when rasterizing a segment."""
ATTACH_SLACK_VOXELS = 1.0
"""An outside bone binds to solid voxels up to this much farther than its nearest one."""
ATTACH_ALONG_VOXELS = 3.0
"""An outside bone whose nearest solid lies within this binds along its length, as a bone drawn
just off a thin limb; one farther off binds at its head, where it turns what it carries: a
bouncer's root runs up the hollow middle of its spring, as far from all of it, and bound along
its length it took the spring up to where the top's filament claimed it (0.97 times nearest bone;
0.68 bound at its head, strongest bone 87% -> 97%, the artist blending the spring from the base
to the top)."""
ATTACH_CHUNK = 2**22
"""Voxel x segment distances computed at a time when attaching an outside bone (96 MiB)."""
LEAF_REACH = 4.0
"""How far beyond its head a leaf looks for its body part, in multiples of its parent's length
(a head bone is often a fifth of the head's height)."""
ALONG_INSIDE_SHARE = 0.1
ALONG_GAP_SHARE = 0.02
"""A ground or control leaf runs along the body when this share of it lies inside the solid and it
keeps on average within this share of the grid's longest side from it (see _runs_along_the_body)."""
NEEDED_SAMPLES = 5_000
"""Solid voxels sampled to tell whether a ground or control bone covers part of the body."""
NEEDED_RATIO = 2.0
NEEDED_GAP_VOXELS = 3.0
NEEDED_SHARE = 0.12
"""A ground or control bone stays when this share of the solid is NEEDED_RATIO times nearer to it
than to every other bone, and NEEDED_GAP_VOXELS or more from them. Measured at resolution 128: the
tanks' roots, which carry the hull, reach 0.15 and 0.24; every root, body and pole target the
artists left unweighted (Fox, Adventurer, Knight, the spider, frog and robots) stays under 0.09."""
SEGMENT_SAMPLES = 33
"""Points along a segment at which it is tested against the solid (stray leaves, leaves along the body)."""
ON_BODY_VOXELS = 1.5
"""A head with a solid voxel's centre this near is on the body, not in the air: the grid misses a
thin tip, as a spider's claw around its IK foot."""
POINT_BONE_VOXELS = 0.5
"""A bone whose every segment is shorter than this (voxels) is a point bone (see segments_to_aim)."""
END_SITE_SAMPLES = 64
"""Points along an end site's segment that tell whether it lies inside the body."""
END_SITE_MIN_VOXELS = 2.0
"""An end site nearer than this to its bone's head (a 1 cm stub) tells less than aiming the bone as
a leaf does."""
END_SITE_BACK_COS = -0.5
"""A tail must not turn back on its chain: the cosine between its bone (head to end site) and
the parent (parent's head to the bone's head) above this. Blender's glTF importer gives a leaf a
tail along the joint's local Y axis, as long as its parent: back up the leg on the Fox's feet (cosine
-0.92) and hands (-0.82). Artists' end sites continue the chain (fingers, heads: 0.99 to 1) or turn
at a right angle (feet: -0.05 to 0.1)."""
END_SITE_AIM_COS = 0.5
END_SITE_AIM_MIN_VOXELS = 1.5
"""Where the body part beyond a bone's head (as `aim_leaves` finds it) has its centroid at least
END_SITE_AIM_MIN_VOXELS from the head, the tail must point within arccos(END_SITE_AIM_COS)
(60 degrees) of it. Importers' tails point sideways out of CesiumMan's neck (cosine -0.09) and
feet (0.01 to 0.04); artists' end sites point into heads and along shins (0.84 to 1) and along
thumbs and fingers (0.74 to 0.95) at resolution 128. A part closer to the head than that shows no
direction (the Knight's feet). No angle tells the Fox's importer-made head tail (0.71 to 0.76)
from the Knight's thumbs; its length does (IMPORTED_LEAF_LENGTH_TOLERANCE)."""
IMPORTED_LEAF_LENGTH_TOLERANCE = 1e-4
"""A leaf's tail within this share of its parent's bone length is as long as it: Blender's glTF and FBX
importers give a leaf bone the length of its parent and the joint's own axis, which points anywhere
(40 degrees off the Fox's head, as far off as the Knight's thumbs are drawn). Float32 rounding
leaves the six shared models' leaves within 4e-5 of their parents; a hand-drawn leaf that long is
one cut from its parent (Subdivide), and continuing the parent, as an inferred leaf does, redraws it."""
END_SITE_AIM_SAMPLES_PER_AXIS = 12
"""Solid points per axis that find that part's direction: a coarse centroid is enough for an
angle. The 32 that aim a leaf added 0.06 s at 128 to CesiumMan's 0.45 s from the add-on, 12 add 0.02 s."""
SHADOW_SAMPLES = 16
SHADOW_RATIO = 0.25
SHADOW_COS = 0.9
SHADOW_COVER = 0.5
"""When a segment to one of several children is another bone's (see shadowed_segments)."""
AIM_SAMPLES_PER_AXIS = 32
"""Solid voxels sampled per axis of the box around a leaf's head when aiming it."""
LEAF_TO_HEAD_COS = 0.85
"""A leaf ends at another chain's head that lies within arccos(LEAF_TO_HEAD_COS) (32 degrees) of its
direction (see leaves_to_heads): the Knight's shins point 20 and 21 degrees from its ankles."""


def misleading_end_sites(
    heads: np.ndarray, parents: np.ndarray, deform: np.ndarray, solid: np.ndarray, tails: np.ndarray | None = None
) -> np.ndarray:
    """End sites (children that take no weight and have none) that would mislead their bone.

    An end site, such as a Blender bone's tail, ends its bone when it means something: the bone
    has no other child to run to and the segment to it is at least END_SITE_MIN_VOXELS long. A
    file's own end node is the artist's: it stays when END_SITE_MIN_VOXELS of its segment lie
    inside the body, wherever it starts (a tank's track bone starts in the air inside the track's
    loop and ends in its link; the zoo's tanks 0.74 and 0.44 -> 0.67 and 0.37 times nearest bone,
    the Skull 0.55 -> 0.52, where the segment had to lie mostly inside), and it may turn back on
    its chain (the zoo rat's back feet, cosine -0.93) or off its part (the crab's eyebrows). After
    Blender's default glTF or FBX import, tails are arbitrary (1 cm stubs pointing up, a 5 m tail
    on the hips, back up a limb, sideways out of a neck): a tail stays only when its segment lies
    mostly inside the body, follows the body (`_follows_the_body`) and is not exactly as long as
    its parent's bone (`_as_long_as_its_parent`). An ignored end site's bone runs to its other
    children or is aimed as a leaf.

    Parameters
    ----------
    heads : (J, 3) float64, voxel units
    parents : (J,) int64
    deform : (J,) bool
    solid : (X, Y, Z) bool
    tails : (J,) bool or None
        End sites that are editors' tails (see `Skeleton.tails`).

    Returns
    -------
    (J,) bool
    """
    has_children = np.isin(np.arange(len(parents)), parents)
    misleading = np.zeros(len(parents), dtype=bool)
    for site in np.flatnonzero(~deform & ~has_children & (parents >= 0)):
        bone = parents[site]
        others = np.flatnonzero((parents == bone) & (np.arange(len(parents)) != site))
        if np.any(deform[others] | has_children[others]):
            misleading[site] = True
            continue
        head, tail = heads[bone], heads[site]
        length = float(np.linalg.norm(tail - head))
        steps = np.linspace(0, 1, END_SITE_SAMPLES)[:, None]  # as many for a stub as for a tail at 1e7
        inside = _in_solid(head + steps * (tail - head), solid).mean()
        if tails is None or not tails[site]:  # inside the body for END_SITE_MIN_VOXELS, so as long
            misleading[site] = inside * length < END_SITE_MIN_VOXELS
        else:
            misleading[site] = not (
                inside >= 0.5
                and length >= END_SITE_MIN_VOXELS
                and _follows_the_body(heads, parents, site, solid)
                and not _as_long_as_its_parent(heads, parents, tails, site)
            )
    return misleading


def _as_long_as_its_parent(heads: np.ndarray, parents: np.ndarray, tails: np.ndarray, site: int) -> bool:
    """Whether the tail at `site` makes its bone as long as the parent's bone, head to tail
    (IMPORTED_LEAF_LENGTH_TOLERANCE): an importer's default, which tells nothing an inferred leaf
    does not."""
    bone = parents[site]
    parent_tail = np.flatnonzero((parents == parents[bone]) & tails) if parents[bone] >= 0 else []
    if not len(parent_tail):
        return False
    length = float(np.linalg.norm(heads[site] - heads[bone]))
    parent_length = float(np.linalg.norm(heads[parent_tail[0]] - heads[parents[bone]]))
    return abs(length - parent_length) <= IMPORTED_LEAF_LENGTH_TOLERANCE * max(length, parent_length)


def _follows_the_body(heads: np.ndarray, parents: np.ndarray, site: int, solid: np.ndarray) -> bool:
    """Whether the end site's bone, from its head to heads[site], keeps its chain's way
    (END_SITE_BACK_COS) and points into the body part beyond the head (END_SITE_AIM_COS): the
    solid near the head that is no nearer to any link between the other joints."""
    bone = parents[site]
    head, along = heads[bone], heads[site] - heads[bone]
    if parents[bone] >= 0:
        before = head - heads[parents[bone]]
        if float(along @ before) < END_SITE_BACK_COS * float(np.linalg.norm(along) * np.linalg.norm(before)):
            return False
    links = np.flatnonzero((parents >= 0) & (np.arange(len(parents)) != site))
    others = np.stack([heads[parents[links]], heads[links]], axis=1)
    before_length = float(np.linalg.norm(head - heads[parents[bone]])) if parents[bone] >= 0 else 0.0
    reach = max(LEAF_REACH * max(before_length, float(np.linalg.norm(along))), 2.0)
    points = _body_part_beyond(head, reach, others, solid, END_SITE_AIM_SAMPLES_PER_AXIS)
    towards = points.mean(axis=0) - head if len(points) else np.zeros(3)
    if np.linalg.norm(towards) < END_SITE_AIM_MIN_VOXELS:
        return True
    return float(along @ towards) >= END_SITE_AIM_COS * float(np.linalg.norm(along) * np.linalg.norm(towards))


def bone_segments(
    skeleton: Skeleton, sources: np.ndarray, ignored: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The filaments of the heat-source joints: `joint_segments`, less those that run along
    another bone (`shadowed_segments`) or to a leaf off to the side (`offset_leaves`).

    Returns
    -------
    segments : (S, 2, 3) float64, model units
    owner : (S,) int64, the joint each segment belongs to
    """
    segments, owner, child = joint_segments(skeleton, sources, ignored)
    heads, parents = skeleton.heads, skeleton.parents
    offset = offset_leaves(heads, parents, skeleton.deform, owner, child)
    keep = ~offset & ~shadowed_segments(segments, owner, child, parents, ~offset)
    return segments[keep], owner[keep]


def joint_segments(
    skeleton: Skeleton, sources: np.ndarray, ignored: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each heat-source joint to each of its children.

    Children that take no weight (end sites) still end a segment, unless `ignored`. A joint with
    no children gets a short segment continuing its parent's direction.

    Parameters
    ----------
    skeleton : Skeleton
    sources : (J,) bool
        Joints that emit heat.
    ignored : (J,) bool or None
        Children that end no segment (misleading end sites).

    Returns
    -------
    segments : (S, 2, 3) float64, model units
    owner : (S,) int64, the joint each segment belongs to
    child : (S,) int64, the child each segment runs to, -1 for a leaf's
    """
    heads, parents = skeleton.heads, skeleton.parents
    ignored = np.zeros(len(parents), dtype=bool) if ignored is None else ignored
    segments, owner, child = [], [], []
    for joint in np.flatnonzero(sources):
        children = np.flatnonzero((parents == joint) & ~ignored)
        if len(children):
            tails, ends = heads[children], children
        elif parents[joint] >= 0:
            tails, ends = heads[joint] + LEAF_LENGTH_RATIO * (heads[joint] - heads[parents[joint]])[None], [-1]
        else:
            tails, ends = heads[joint][None], [-1]
        for tail, end in zip(tails, ends, strict=True):
            segments.append((heads[joint], tail))
            owner.append(joint)
            child.append(end)
    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)
    return segments, np.asarray(owner, dtype=np.int64), np.asarray(child, dtype=np.int64)


def offset_leaves(
    heads: np.ndarray, parents: np.ndarray, deform: np.ndarray, owner: np.ndarray, child: np.ndarray
) -> np.ndarray:
    """Segments from a joint to a leaf child (one with no deforming child of its own) that lies
    farther off than the child that continues the joint: the eyebrows on a blob's or a crab's head
    bone, whose segments ran diagonally through the body (the head's continuation is the bone up
    through it) and took it from the bones there (the zoo's Enemy and Crab), or the wings and the
    abdomen hung from a wasp's neck, whose segments ran through its head and back through its
    thorax.

    The continuing child is the one that goes on most nearly the way the joint's parent came in;
    for a root, the one with the most deforming descendants. A root where several children tie
    for that (a tank's hull bone over its track links, a hand of one-bone fingers) keeps every
    segment: nothing tells which of them is the body's.

    Parameters
    ----------
    heads : (J, 3) float64
    parents : (J,) int64, parents before children
    deform : (J,) bool
    owner : (S,) int64, the joint each segment belongs to
    child : (S,) int64, the child each segment runs to, -1 for a leaf's

    Returns
    -------
    (S,) bool
    """
    descendants = np.zeros(len(parents))  # deforming ones
    for joint in range(len(parents) - 1, -1, -1):  # children before parents: each is counted when its parent adds it
        if parents[joint] >= 0 and deform[joint]:
            descendants[parents[joint]] += 1 + descendants[joint]
    leaf = np.ones(len(parents), dtype=bool)
    leaf[parents[(parents >= 0) & deform]] = False
    offset = np.zeros(len(owner), dtype=bool)
    to_child = np.flatnonzero(child >= 0)
    by_owner = to_child[np.argsort(owner[to_child], kind="stable")]
    joints, starts, counts = np.unique(owner[by_owner], return_index=True, return_counts=True)
    for joint, start, count in zip(joints, starts, counts, strict=True):
        if count < 2:
            continue
        mine = by_owner[start : start + count]
        kids = child[mine]
        reach = np.linalg.norm(heads[kids] - heads[joint], axis=1)
        incoming = heads[joint] - heads[parents[joint]] if parents[joint] >= 0 else np.zeros(3)
        if np.linalg.norm(incoming) > 0:
            cos = (heads[kids] - heads[joint]) @ incoming / np.maximum(reach * np.linalg.norm(incoming), 1e-12)
            main = int(np.argmax(cos))
        else:
            below = descendants[kids]
            if np.count_nonzero(below == below.max()) > 1:
                continue
            main = int(np.argmax(below))
        offset[mine] = leaf[kids] & (reach > reach[main])
    return offset


def shadowed_segments(
    segments: np.ndarray, owner: np.ndarray, child: np.ndarray, parents: np.ndarray, kept: np.ndarray
) -> np.ndarray:
    """Segments from a joint with several children to one of them that run along other bones below
    the joint.

    A robot's body bone has children all over its torso (a head, legs, an eye, a gun on top); the
    segment to the gun runs up through the torso beside the head bone's own segment, and would take
    the torso from it. An animal's body bone in the middle of its back has a hips bone behind it
    whose torso bone runs forward again (the zoo's rat), and a snake's floor root has segments up
    its coils beside the body chain's own: those took the back and the coils from the bones the
    artists give them. A segment to a child is another bone's when the segments that run the same
    way or back along it (|cos| SHADOW_COS or more), of the joints below it that have one segment
    each (a bone's own body, not a hub's reach to a child of its own), lie beside at least
    SHADOW_COVER of it and, on average over SHADOW_SAMPLES points along it, within SHADOW_RATIO of
    its length of the nearest of them. The child's own bones that go on ahead of it (cos above 0)
    are not alongside it: a spine goes on past each of its joints. A wasp's neck reaches back
    through the thorax to the abdomen; that is the neck's reach, not the thorax bone's body.

    Parameters
    ----------
    segments : (S, 2, 3) float64, any one unit
    owner : (S,) int64
    child : (S,) int64, the child each segment runs to, -1 for a leaf's
    parents : (J,) int64, parents before children
    kept : (S,) bool, the segments that stay by other rules, the only ones that can lie alongside

    Returns
    -------
    (S,) bool
    """
    shadowed = np.zeros(len(segments), dtype=bool)
    counts = np.bincount(owner, minlength=owner.max(initial=-1) + 1)
    steps = (np.arange(SHADOW_SAMPLES) + 0.5)[:, None] / SHADOW_SAMPLES
    along = segments[:, 1] - segments[:, 0]
    length = np.linalg.norm(along, axis=1)
    first, after = _subtrees(parents)
    single = (np.bincount(owner[kept], minlength=len(counts)) == 1)[owner]
    for i in np.flatnonzero((counts[owner] > 1) & (child >= 0) & (length > 0)):
        cos = along @ along[i] / np.maximum(length * length[i], 1e-300)
        below = (first[owner] > first[owner[i]]) & (first[owner] < after[owner[i]])
        ahead = (first[owner] >= first[child[i]]) & (first[owner] < after[child[i]]) & (cos > 0)
        alongside = kept & single & below & ~ahead & (np.abs(cos) >= SHADOW_COS) & (length > 0)
        others = np.flatnonzero(alongside)
        if not len(others):
            continue
        points = segments[i, 0] + steps * along[i]
        near = distance_to_segments(points[:, None], segments[others, 0], segments[others, 1])
        from_start = points[:, None] - segments[others, 0]
        beside = np.einsum("pkc,kc->pk", from_start, along[others]) / length[others] ** 2  # share along each
        beside = (beside >= 0) & (beside <= 1) & (near < SHADOW_RATIO * length[i])
        close = near.min(axis=1).mean() < SHADOW_RATIO * length[i]
        shadowed[i] = close and beside.any(axis=1).mean() >= SHADOW_COVER
    return shadowed


def _subtrees(parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's subtree as a range of a depth-first numbering: joint d lies in a's subtree
    (d == a included) when ``first[a] <= first[d] < after[a]``.

    Parameters
    ----------
    parents : (J,) int64, parents before children

    Returns
    -------
    first, after : (J,) int64
    """
    size = np.ones(len(parents), dtype=np.int64)
    for joint in range(len(parents) - 1, -1, -1):  # children before parents
        if parents[joint] >= 0:
            size[parents[joint]] += size[joint]
    first = np.zeros(len(parents), dtype=np.int64)
    free = np.zeros(len(parents), dtype=np.int64)  # the next number a child of each joint takes
    roots = 0
    for joint, parent in enumerate(parents.tolist()):
        if parent >= 0:
            first[joint] = free[parent]
            free[parent] += size[joint]
        else:
            first[joint] = roots
            roots += size[joint]
        free[joint] = first[joint] + 1
    return first, first + size


def _in_solid(points: np.ndarray, solid: np.ndarray) -> np.ndarray:
    """(N, 3) points in voxel units -> (N,) bool: inside a solid voxel (False off the grid)."""
    cells = np.floor(points).astype(np.int64)
    inside = np.all((cells >= 0) & (cells < solid.shape), axis=1)
    inside[inside] = solid[cells[inside, 0], cells[inside, 1], cells[inside, 2]]
    return inside


def _near_solid(points: np.ndarray, solid: np.ndarray, radius: float) -> np.ndarray:
    """(N, 3) points in voxel units -> (N,) bool: a solid voxel's centre lies within `radius`."""
    reach = int(np.ceil(radius))
    steps = np.arange(-reach, reach + 1)
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
    cells = np.floor(points).astype(np.int64)
    near = np.zeros(len(points), dtype=bool)
    for offset in offsets:
        centre = cells + offset + 0.5
        close = np.linalg.norm(centre - points, axis=1) <= radius
        near |= close & _in_solid(centre, solid)
    return near


def ground_controls(heads: np.ndarray, parents: np.ndarray, solid: np.ndarray) -> np.ndarray:
    """Joints that are ground or control bones: their head and every ancestor's lie outside the solid,
    more than ON_BODY_VOXELS from it (the zoo's spider 0.53 -> 0.35 times nearest bone, its back
    IK feet at claw tips 1 voxel off the solid at 128, where its other feet lie inside).

    A game rig's root sits on the floor between the feet, and IK targets and pole targets hang
    from it in the air; glTF keeps no deform flag to tell them apart, but a bone inside the body
    never has only such bones above it. A bone outside the body under one inside it (a prop, a
    ponytail) is not one of them.

    Parameters
    ----------
    heads : (J, 3) float64, voxel units
    parents : (J,) int64, parents before children, -1 for roots
    solid : (X, Y, Z) bool

    Returns
    -------
    (J,) bool
    """
    ground = ~_near_solid(heads, solid, ON_BODY_VOXELS)
    for joint in np.flatnonzero(parents >= 0):
        ground[joint] &= ground[parents[joint]]
    return ground


def stray_leaves(segments: np.ndarray, owner: np.ndarray, leaves: np.ndarray, solid: np.ndarray) -> np.ndarray:
    """Leaves whose every segment keeps more than NEEDED_GAP_VOXELS from the solid: controls such
    as a snake's pole target, hanging in the air from a root inside its body.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    owner : (S,) int64
    leaves : (J,) bool, joints with no child that takes weight
    solid : (X, Y, Z) bool

    Returns
    -------
    (J,) bool
    """
    stray = np.zeros(len(leaves), dtype=bool)
    steps = np.linspace(0, 1, SEGMENT_SAMPLES)[:, None]
    for joint in np.intersect1d(np.flatnonzero(leaves), owner):
        mine = clip_to_grid(segments[owner == joint], solid.shape)
        points = np.concatenate([a + steps * (b - a) for a, b in mine])
        if _in_solid(points, solid).any():
            continue
        # Only the solid in the box around the segments, grown by the gap, can be that near.
        low = np.clip(np.floor(points.min(axis=0) - NEEDED_GAP_VOXELS).astype(np.int64), 0, solid.shape)
        high = np.clip(np.ceil(points.max(axis=0) + NEEDED_GAP_VOXELS).astype(np.int64) + 1, 0, solid.shape)
        near = np.argwhere(solid[low[0] : high[0], low[1] : high[1], low[2] : high[2]]) + low + 0.5
        stray[joint] = not len(near) or all(distance_to_segments(near, a, b).min() > NEEDED_GAP_VOXELS for a, b in mine)
    return stray


def needed_controls(
    segments: np.ndarray, owner: np.ndarray, candidates: np.ndarray, leaves: np.ndarray, solid: np.ndarray
) -> np.ndarray:
    """Ground or control candidates that part of the body needs: dropping them would leave it far from
    every other bone, or they run along the body as a deforming bone does.

    A tank's root sits just below its hull and its track bones on the floor, and they carry the hull
    and the tracks; an animal's IK feet hang from the root under its feet and carry them. A game
    rig's root between the feet and the pole targets in front of the knees carry nothing the legs
    do not cover. A candidate is needed when some share of the solid (NEEDED_SHARE) is more than
    NEEDED_RATIO times nearer to it than to any bone that stays, and at least NEEDED_GAP_VOXELS
    from those; or when it is a leaf (no child that takes weight) whose segments run along the
    body (`_runs_along_the_body`).

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units, of every candidate and every other heat source
    owner : (S,) int64
    candidates : (J,) bool
    leaves : (J,) bool, joints with no child that takes weight
    solid : (X, Y, Z) bool

    Returns
    -------
    (J,) bool, the candidates to keep as heat sources
    """
    needed = np.zeros(len(candidates), dtype=bool)
    if (candidates & leaves).any():
        from scipy.spatial import cKDTree  # here: few rigs need it, and its import cost every run 0.05-0.09 s

        surface = cKDTree(np.argwhere(_surface(solid)))  # once for every leaf
        for joint in np.flatnonzero(candidates & leaves):
            needed[joint] = _runs_along_the_body(clip_to_grid(segments[owner == joint], solid.shape), solid, surface)
    stays = ~candidates[owner]
    if not stays.any() or not candidates[owner].any():
        return needed
    cells = np.flatnonzero(solid)
    sample = np.unravel_index(cells[:: max(1, len(cells) // NEEDED_SAMPLES)], solid.shape)
    points = np.stack(sample, axis=1) + 0.5
    kept = np.full(len(points), np.inf)
    for chunk in np.array_split(np.flatnonzero(stays), max(1, stays.sum() // 64)):
        kept = np.minimum(kept, distance_to_segments(points[:, None], segments[chunk, 0], segments[chunk, 1]).min(1))
    for joint in np.unique(owner[~stays]):
        mine = owner == joint
        near = distance_to_segments(points[:, None], segments[mine, 0], segments[mine, 1]).min(axis=1)
        alone = (kept > NEEDED_RATIO * near) & (kept > NEEDED_GAP_VOXELS)
        needed[joint] |= alone.mean() > NEEDED_SHARE
    return needed


def _surface(solid: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool: the solid voxels with a face on the outside (or on the grid's edge). The solid
    voxel nearest to any outside cell is one of them (a step from an inner one towards the cell
    would be nearer), so they answer distances to the solid for a few cells at a fraction of a
    distance transform's cost (0.13 s for a 123 x 59 x 133 grid)."""
    padded = np.pad(solid, 1)
    enclosed = solid.copy()
    for axis in range(3):
        for start in (0, 2):  # the neighbour before and the one after along the axis
            window = [slice(1, -1)] * 3
            window[axis] = slice(start, padded.shape[axis] - 2 + start)
            enclosed &= padded[tuple(window)]
    return solid & ~enclosed


def _runs_along_the_body(segments: np.ndarray, solid: np.ndarray, surface: "cKDTree") -> bool:
    """Whether (K, 2, 3) segments (voxel units, inside the grid) lie partly inside the solid
    (ALONG_INSIDE_SHARE of their length or more) and on average within ALONG_GAP_SHARE of the grid's
    size from it; `surface` is a tree of the solid's surface voxels (`_surface`).

    Measured at resolution 128: the rat's feet, the spider's feet and the tank's tracks, which the
    artists weighted, run 0.02 to 2.2 voxels from the body with 16% to 98% inside; the roots and
    pole targets they left unweighted, 3.1 voxels or more with 0% to 26% inside, and the Adventurer's
    root, nearest at 3.1 voxels, 2% inside.
    """
    steps = np.linspace(0, 1, SEGMENT_SAMPLES)[:, None, None]
    points = (segments[None, :, 0] + steps * (segments[None, :, 1] - segments[None, :, 0])).reshape(-1, 3)
    cells = np.clip(np.floor(points).astype(np.int64), 0, np.array(solid.shape) - 1)
    distance = np.where(solid[cells[:, 0], cells[:, 1], cells[:, 2]], 0.0, surface.query(cells)[0])
    inside = _in_solid(points, solid).mean()
    return bool(inside >= ALONG_INSIDE_SHARE and distance.mean() <= ALONG_GAP_SHARE * max(solid.shape))


def _solid_samples_around(
    centre: np.ndarray, reach: float, solid: np.ndarray, per_axis: int = AIM_SAMPLES_PER_AXIS
) -> np.ndarray:
    """Points of the solid within `reach` of `centre`, at most `per_axis` per axis.

    The points lie on a lattice through the centre itself, so that their spacing tilts no
    direction.

    Returns
    -------
    (N, 3) float64, voxel units
    """
    step = max(1.0, 2 * reach / per_axis)
    offsets = step * np.arange(-np.floor(reach / step), np.floor(reach / step) + 1)
    grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 3)
    points = centre + grid[np.linalg.norm(grid, axis=1) <= reach]
    return points[_in_solid(points, solid)]


def _body_part_beyond(
    head: np.ndarray, reach: float, others: np.ndarray, solid: np.ndarray, per_axis: int = AIM_SAMPLES_PER_AXIS
) -> np.ndarray:
    """Sampled points of the solid within `reach` of `head` (at most `per_axis` per axis) that are
    no nearer to any of the (K, 2, 3) `others` segments: (N, 3), voxel units."""
    points = _solid_samples_around(head, reach, solid, per_axis)
    if not len(others):
        return points
    nearest_other = distance_to_segments(points[:, None], others[:, 0], others[:, 1]).min(axis=1)
    return points[np.linalg.norm(points - head, axis=1) <= nearest_other + 1e-6]


def segments_to_aim(segments: np.ndarray, owner: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which segments `aim_leaves` turns, and the length that bounds where each one looks.

    A leaf's segment looks within LEAF_REACH of its own length. So does a point bone, whose
    children all start at its head (a lever's root under the lever at the pivot): with no length
    of its own it would heat a single voxel, so it looks within LEAF_REACH of its children's
    longest segment and spans the part of the body beyond its head that is theirs no more.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    owner : (S,) int64
    parents : (J,) int64

    Returns
    -------
    aim : (S,) bool
    lengths : (S,) float64, voxel units
    """
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    aim = ~np.isin(owner, parents)
    longest = np.zeros(len(parents))
    np.maximum.at(longest, owner, lengths)
    for joint in np.unique(owner[np.isin(owner, parents)]):
        below = np.isin(owner, np.flatnonzero(parents == joint))
        if longest[joint] < POINT_BONE_VOXELS and below.any():
            aim[owner == joint] = True
            lengths[owner == joint] = lengths[below].max()
    return aim, lengths


def leaves_to_heads(
    segments: np.ndarray,
    owner: np.ndarray,
    aim: np.ndarray,
    heads: np.ndarray,
    parents: np.ndarray,
    sources: np.ndarray,
    solid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """End a leaf at the head of a joint off its chain that starts where the leaf's body part ends.

    A rig whose feet hang from the root (IK feet) leaves the shin a leaf with the foot's head at the
    ankle, where the artist's shin bone ended: the Knight's `.glb` keeps that end as `LowerLeg.L_end`,
    which Blender's importer loses. Continued and aimed, the shin ran into the foot, and the foot,
    aimed away from it, up the shin. A leaf's segment (`aim`, owned by a joint with no children)
    ends at the nearest head of a heat source that is neither it nor above it, lies within
    LEAF_TO_HEAD_COS of the segment's direction, no farther than the segment is long and at least
    END_SITE_MIN_VOXELS from its head, with most of the way to it inside the solid; it is then not
    aimed.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    owner : (S,) int64
    aim : (S,) bool, segments `aim_leaves` would turn
    heads : (J, 3) float64, voxel units
    parents : (J,) int64, the tree as the segments see it
    sources : (J,) bool, the heat sources, whose heads a leaf may end at
    solid : (X, Y, Z) bool

    Returns
    -------
    segments : (S, 2, 3) float64, those leaves' tails moved to the heads
    aim : (S,) bool, less those leaves
    """
    segments, aim = segments.copy(), aim.copy()
    steps = np.linspace(0, 1, END_SITE_SAMPLES)[:, None]
    for i in np.flatnonzero(aim & ~np.isin(owner, parents)):
        head, along = segments[i, 0], segments[i, 1] - segments[i, 0]
        length = float(np.linalg.norm(along))
        above, joint = [], int(owner[i])
        while joint >= 0:
            above.append(joint)
            joint = int(parents[joint])
        offsets = heads - head
        distance = np.linalg.norm(offsets, axis=1)
        ahead = (
            sources
            & ~np.isin(np.arange(len(heads)), above)
            & (distance >= END_SITE_MIN_VOXELS)
            & (distance <= length)
            & (offsets @ along >= LEAF_TO_HEAD_COS * distance * length)
        )
        for joint in np.flatnonzero(ahead)[np.argsort(distance[ahead])]:
            if _in_solid(head + steps * offsets[joint], solid).mean() >= 0.5:
                segments[i, 1], aim[i] = heads[joint], False
                break
    return segments, aim


def aim_leaves(
    segments: np.ndarray, leaf: np.ndarray, solid: np.ndarray, lengths: np.ndarray | None = None
) -> np.ndarray:
    """Turn each leaf's segment toward the part of the body beyond its head, and span it.

    Continuing the parent's direction can leave the body at once: a toe bone that continues the
    ankle's downward slope points into the floor while the foot runs forward; and a head bone as
    long as a short neck leaves most of a skull unheated, so its weights swing with where the
    voxel grid falls. The body part beyond a leaf's head is the solid near the head that is no
    nearer to any other segment; the leaf runs from its head through that part's centroid to as
    far again. Along a straight limb that is the parent's direction. A leaf whose head is outside
    the solid is left as it is.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    leaf : (S,) bool, segments of joints with no children (and point bones, see `segments_to_aim`)
    solid : (X, Y, Z) bool
    lengths : (S,) float64, voxel units, bounding where each segment looks (default: its length)

    Returns
    -------
    (S, 2, 3) float64, leaf tails moved
    """
    aimed = segments.copy()
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1) if lengths is None else lengths
    for i in np.flatnonzero(leaf):
        head = segments[i, 0]
        length = float(lengths[i])
        if length == 0 or not _in_solid(head[None], solid)[0]:
            continue  # a leaf outside the body stays as it is, to be clipped or attached
        reach = max(LEAF_REACH * length, 2.0)
        others = np.flatnonzero(np.arange(len(segments)) != i)
        # A segment farther than 2 * reach from the head is farther than reach from every point.
        others = others[distance_to_segments(head, segments[others, 0], segments[others, 1]) <= 2 * reach]
        points = _body_part_beyond(head, reach, segments[others], solid)
        if len(points):  # sampled again, finer, over just the extent of the part
            points = _body_part_beyond(
                head, min(reach, np.linalg.norm(points - head, axis=1).max() + 2), segments[others], solid
            )
        direction = points.mean(axis=0) - head if len(points) else np.zeros(3)
        if np.linalg.norm(direction) > 0:
            aimed[i, 1] = head + 2 * direction  # through the centroid to the far side of that body part
    return aimed


def clip_to_grid(segments: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Each segment cut to the part inside the grid's box; one that misses the box is moved onto it.

    Only voxels inside the grid can be seeds, and a bone far off the mesh (a joint at 1e7) would
    otherwise be rasterized over millions of voxel lengths.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    shape : (3,) grid shape

    Returns
    -------
    (S, 2, 3) float64 within [0, shape]
    """
    a, d = segments[:, 0], segments[:, 1] - segments[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = -a / d, (np.asarray(shape) - a) / d
    enter = np.where(d == 0, np.where((a >= 0) & (a <= shape), 0.0, np.inf), np.minimum(t0, t1)).max(axis=1)
    leave = np.where(d == 0, np.where((a >= 0) & (a <= shape), 1.0, -np.inf), np.maximum(t0, t1)).min(axis=1)
    enter, leave = np.maximum(enter, 0), np.minimum(leave, 1)
    crosses = enter <= leave
    ends = np.where(crosses[:, None], np.stack([enter, leave], axis=1), 0)
    clipped = a[:, None] + ends[..., None] * d[:, None]
    return np.where(crosses[:, None, None], clipped, np.clip(segments, 0, np.asarray(shape)))


def _attach_cells(
    solid_cells: np.ndarray, segments: np.ndarray, claimed_gap: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """The solid voxels a bone wholly outside the solid binds to: those within ATTACH_SLACK_VOXELS
    of its nearest, among the voxels that much nearer to it than to the filament of any bone
    inside the solid (among all, where none is), and how far that nearest one is.

    A bouncer's root runs up the empty middle of its hollow base to the top pad; the solid nearest
    to it is the pad, which the top bone's filament runs into, and the base it carries lies
    farther away.

    Parameters
    ----------
    solid_cells : (N, 3) int64, every solid voxel
    segments : (K, 2, 3) float64, voxel units, the bone's
    claimed_gap : (N,) float64, voxel units, each solid voxel's distance to the nearest voxel that
        the filament of a bone with some of it inside the solid runs through

    Returns
    -------
    cells : (A, 3) int64
    nearest : (A,) int64, the segment nearest to each
    closest : float, voxel units, from the segments to the nearest of them
    """
    gap = np.empty(len(solid_cells))
    nearest = np.empty(len(solid_cells), dtype=np.int64)
    for chunk in np.array_split(np.arange(len(solid_cells)), max(1, len(solid_cells) * len(segments) // ATTACH_CHUNK)):
        distance = distance_to_segments(solid_cells[chunk, None] + 0.5, segments[:, 0], segments[:, 1])
        gap[chunk], nearest[chunk] = distance.min(axis=1), distance.argmin(axis=1)
    own = gap + ATTACH_SLACK_VOXELS < claimed_gap  # nearer by a voxel at least: the grid rounds both
    pool = own if own.any() else np.ones(len(gap), dtype=bool)
    closest = float(gap[pool].min())
    close = pool & (gap <= closest + ATTACH_SLACK_VOXELS)
    return solid_cells[close], nearest[close], closest


def seed_voxels(segments: np.ndarray, owner: np.ndarray, solid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize segments (in voxel units) into the solid; each voxel goes to the nearest bone.

    The part of a segment outside the solid is dropped. A joint none of whose segments touch
    the solid is bound to the solid voxels nearest to it (see `_attach_cells`), or nearest to its
    head where none lies within ATTACH_ALONG_VOXELS.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    owner : (S,) int64
    solid : (X, Y, Z) bool

    Returns
    -------
    seeds : (X, Y, Z) int32
        Owning joint of each seed voxel, -1 elsewhere.
    attached : (A,) int64
        Joints that lay wholly outside the solid and were attached to its surface.
    """
    shape = np.array(solid.shape)
    segments = clip_to_grid(segments, solid.shape)
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    counts = np.maximum(np.ceil(lengths * SAMPLES_PER_VOXEL).astype(np.int64), 1) + 1
    seg, step = expand_runs(counts)
    t = step / (counts[seg] - 1).clip(1)
    points = segments[seg, 0] + t[:, None] * (segments[seg, 1] - segments[seg, 0])
    cells = np.clip(np.floor(points).astype(np.int64), 0, shape - 1)
    inside = solid[cells[:, 0], cells[:, 1], cells[:, 2]]

    outside_joints = np.setdiff1d(owner, owner[seg[inside]])
    attached = []
    if len(outside_joints):
        unclaimed = np.ones(solid.shape, dtype=bool)
        unclaimed[tuple(cells[~np.isin(owner[seg], outside_joints)].T)] = False  # inside the solid or not
        solid_cells = np.argwhere(solid)
        claimed_gap = (
            ndimage.distance_transform_edt(unclaimed)[tuple(solid_cells.T)]
            if not unclaimed.all()
            else np.full(len(solid_cells), np.inf)
        )
        for joint in outside_joints:
            mine = np.flatnonzero(owner == joint)
            hits, nearest, gap = _attach_cells(solid_cells, segments[mine], claimed_gap)
            if gap > ATTACH_ALONG_VOXELS:
                head = segments[mine[:1]][:, [0, 0]]  # every segment of a bone starts at its head
                hits, nearest, _ = _attach_cells(solid_cells, head, claimed_gap)
            cells = np.concatenate([cells, hits])
            seg = np.concatenate([seg, mine[nearest]])
            inside = np.concatenate([inside, np.ones(len(hits), dtype=bool)])
            attached.append(joint)

    cells, seg = cells[inside], seg[inside]
    # Rounded so that a voxel as near to two segments (beside the joint they share) goes to the
    # first, whatever the rounding of the model's scale.
    distance = np.round(distance_to_segments(cells + 0.5, segments[seg, 0], segments[seg, 1]), 9)
    flat = np.ravel_multi_index(cells.T, solid.shape)
    order = np.lexsort((distance, flat))
    first = np.unique(flat[order], return_index=True)[1]
    seeds = np.full(solid.shape, -1, dtype=np.int32)
    seeds.ravel()[flat[order][first]] = owner[seg[order][first]]
    return seeds, np.asarray(attached, dtype=np.int64)
