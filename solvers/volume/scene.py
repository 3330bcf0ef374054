"""The volumetric soft-tissue model of a scene: CT labels + plan -> voxel grid,
boundary conditions, displacement (DESIGN.md 2.7; docs/surgery.md).

Region of interest. The box around the moving bone (bone voxels whose centre
lies in a moving segment; if nothing moves, in any segment) and the free skin, grown by `margin_mm` on every
side and clipped to the CT. The voxel counts are rounded up to a multiple of
8 so that -pc_type mg can coarsen the grid three times.

Coarsening (CT labels -> voxels of `voxel_mm`). Each coarse voxel takes the CT
voxels whose centres fall in it (or, along an axis where the CT is coarser
than the voxel, the CT voxel containing its centre). Volume fractions of air
(outside and inner), soft tissue and bone decide its kind by plurality, ties
going to bone, then tissue. A tissue voxel's Young's modulus is the
volume-fraction mean of its soft-tissue classes' moduli (the stiffness table,
relative values; `homogeneous` gives every soft class the same modulus).

Boundary conditions. Nodes touching bone move with the rigid transform of the
segment holding the bone voxel's centre (first moving segment, as the plan's
order; bone of no moving segment is fixed). Nodes on the region's faces are
fixed (fixed_faces=False leaves the cut traction-free: a bound on what the
cut does, and the translation invariance test). Nodes touching no tissue element are fixed at zero (they carry no
stiffness). Tissue not face-connected to an anchored element (one with a face
on bone or on the region's faces) would float: it is dropped (counted in the
log). With teeth = "slip", tissue nodes touching teeth voxels take only the
normal component of the teeth's motion (penalty, solvers/volume/elasticity.py).
With teeth = "contact" (neo-Hookean only) the same nodes are in frictionless
contact with the teeth: they slide and separate, but do not go into the bone
(solvers/volume/hyperelastic.py). With lips = "slit" (neo-Hookean only) the
closed mouth's slit between the lips is cut: the nodes on it are duplicated,
the two lips in frictionless contact (lip_slit says how the slit is found).

The skin displacement at a surface vertex is the trilinear interpolation of
the node field inside its voxel, the weights renormalised over nodes that
carry tissue or bone (a vertex in an air voxel next to the skin is not pulled
towards the zero of empty nodes); a vertex whose voxel has no such node takes
the nearest one within 2 voxels.
"""
import numpy as np
from scipy import ndimage

from facepetsc import hex8
from facepetsc.errors import InputError

from ..log_stages import log_stage
from ..options import knob
from .elasticity import VoxelElasticity
from .hyperelastic import MATERIALS, VoxelHyperelastic

__all__ = ["VolumeScene", "interpolate_nodes", "coarsen", "anchored_tissue", "voxels_to_nodes", "membership",
           "lip_slit", "hanging_tissue", "LABEL_NAMES", "SOFT_CLASSES", "AIR_CLASSES", "TEETH_CHOICES", "LIPS_CHOICES",
           "FRONT_TEETH_MM"]

LABEL_NAMES = ("outside_air", "inner_air", "dark_fat", "bright_fat", "muscle", "skin", "bone")
SOFT_CLASSES = ("dark_fat", "bright_fat", "muscle", "skin")
AIR_CLASSES = ("outside_air", "inner_air")
MG_MULTIPLE = 8
TEETH_CHOICES = ("bonded", "slip", "contact")
LIPS_CHOICES = ("fused", "slit")
HANGING_ZONE = 2          # voxels: how far from the thin layer's voxels hanging_tissue looks
HANGING_FACES = 2         # hanging_tissue: a voxel held by at most this many faces (a chain, a column one voxel thick)
FRONT_TEETH_MM = 10.0     # the front teeth: teeth points within this of the most anterior one


def membership(n_ct, ct_step, lo, h, n):
    """(n, n_ct) 0/1: which CT voxels (centres at a * ct_step) each coarse voxel
    [lo + A h, lo + (A + 1) h) takes; the nearest one where it holds no centre."""
    centres = np.arange(n_ct) * ct_step
    coarse = np.floor((centres - lo) / h).astype(np.int64)
    m = np.zeros((n, n_ct), dtype=np.float32)
    ok = (coarse >= 0) & (coarse < n)
    m[coarse[ok], np.flatnonzero(ok)] = 1.0
    empty = np.flatnonzero(m.sum(axis=1) == 0)
    nearest = np.clip(np.rint((lo + (empty + 0.5) * h) / ct_step).astype(np.int64), 0, n_ct - 1)
    m[empty, nearest] = 1.0
    return m


def coarsen(labels, names, frame, lo, h, shape, moduli):
    """Coarse voxels of the label volume over the box q >= lo, shape (nez, ney, nex).

    Returns (young (nez, ney, nex), bone (bool), label (u1, plurality class)).
    moduli: Young's modulus per soft class name."""
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in names]
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in LABEL_NAMES if n not in index]
    if missing:
        raise InputError(f"model: /tissue/names lacks the volume classes {missing}")
    nez, ney, nex = shape
    mz = membership(labels.shape[0], frame.spacing[2], lo[2], h, nez)
    my = membership(labels.shape[1], frame.spacing[1], lo[1], h, ney)
    mx = membership(labels.shape[2], frame.spacing[0], lo[0], h, nex)
    # crop the CT to the voxels the box takes
    zi, yi, xi = (np.flatnonzero(m.any(axis=0)) for m in (mz, my, mx))
    crop = labels[zi[0]:zi[-1] + 1, yi[0]:yi[-1] + 1, xi[0]:xi[-1] + 1]
    mz, my, mx = mz[:, zi[0]:zi[-1] + 1], my[:, yi[0]:yi[-1] + 1], mx[:, xi[0]:xi[-1] + 1]
    counts = np.zeros((len(LABEL_NAMES), nez, ney, nex), dtype=np.float32)
    for c, name in enumerate(LABEL_NAMES):
        # the three 0/1 sums as matrix products (BLAS); float32 counts stay exact integers (< 2^24)
        onehot = (crop == index[name]).astype(np.float32)
        along_x = onehot @ mx.T                                               # (z, y, X)
        along_y = np.matmul(my, along_x)                                      # (z, Y, X)
        counts[c] = (mz @ along_y.reshape(len(along_y), -1)).reshape(nez, ney, nex)
    total = counts.sum(axis=0)
    air = sum(counts[LABEL_NAMES.index(n)] for n in AIR_CLASSES)
    soft_idx = [LABEL_NAMES.index(n) for n in SOFT_CLASSES]
    soft = counts[soft_idx].sum(axis=0)
    bone_count = counts[LABEL_NAMES.index("bone")]
    bone = (bone_count >= soft) & (bone_count >= air) & (total > 0)
    tissue = ~bone & (soft >= air) & (soft > 0)
    e_soft = np.array([moduli[n] for n in SOFT_CLASSES], dtype=float)
    young = np.where(tissue, np.tensordot(e_soft, counts[soft_idx], axes=1) / np.maximum(soft, 1e-30), 0.0)
    label = np.argmax(counts, axis=0).astype(np.uint8)
    label[bone] = LABEL_NAMES.index("bone")
    soft_major = np.array(soft_idx)[np.argmax(counts[soft_idx], axis=0)]
    label[tissue] = soft_major[tissue]
    label[~bone & ~tissue] = np.where(counts[0] >= counts[1], 0, 1)[~bone & ~tissue]
    return young, bone, label


def voxels_to_nodes(values, reduce=np.logical_or):
    """Per node, the reduction over the (up to 8) voxels around it: (nez+1, ney+1, nex+1)."""
    nez, ney, nex = values.shape
    out = None
    for a in hex8.CORNERS:
        padded = np.zeros((nez + 1, ney + 1, nex + 1), dtype=values.dtype)
        padded[a[2]:a[2] + nez, a[1]:a[1] + ney, a[0]:a[0] + nex] = values
        out = padded if out is None else reduce(out, padded)
    return out


def hanging_tissue(tissue, bone, zone, max_faces=None):
    """Tissue voxels in `zone` held by at most max_faces (default HANGING_FACES) faces: with
    that few face neighbours in tissue or bone, peeled repeatedly (a chain or a column one
    voxel thick goes from its tip to its root; a slab two voxels thick stays).

    The thin-layer rule leaves such remnants in and at the edge of the layer it takes out,
    held by a face or two, or only by edges and nodes: at 3 mm voxels the 8 mm plan's first
    load increment met a negative tangent eigenvalue whose mode sat on the free nodes of one
    of them (docs/volume.md)."""
    max_faces = HANGING_FACES if max_faces is None else max_faces
    tissue = tissue.copy()
    out = np.zeros_like(tissue)
    inner = (slice(1, -1),) * 3
    while True:
        solid = np.pad(tissue | bone, 1)
        neighbours = sum(np.roll(solid, shift, axis=axis)[inner].astype(np.int8)
                         for axis in range(3) for shift in (-1, 1))
        loose = tissue & zone & (neighbours <= max_faces)
        if not loose.any():
            return out
        out |= loose
        tissue &= ~loose


def anchored_tissue(tissue, bone, fixed_faces=True):
    """Tissue voxels face-connected to an element with a face on bone (or on the box's faces when fixed)."""
    padded_bone = np.pad(bone, 1, constant_values=fixed_faces)   # outside the box: anchored if fixed
    anchor = np.zeros_like(tissue)
    inner = (slice(1, -1),) * 3
    for axis in range(3):
        for shift in (-1, 1):
            anchor |= np.roll(padded_bone, shift, axis=axis)[inner]
    anchor &= tissue
    components, _ = ndimage.label(tissue)
    keep = np.unique(components[anchor])
    keep = keep[keep > 0]
    return np.isin(components, keep) & tissue


class VolumeScene:
    """The voxel model of a plan on a model's label volume, identical on every rank."""

    def __init__(self, labels, names, frame, plan, skin, free_vertex, voxel_mm=2.0, poisson=0.45,
                 margin_mm=20.0, moduli=None, teeth="bonded", teeth_points=None, fixed_faces=True,
                 segment_labels=None, comm=None, material="linear", lips="fused", anterior=(0.0, -1.0, 0.0)):
        if material not in MATERIALS:
            raise InputError(f"--material must be one of {MATERIALS}, got {material!r}")
        if teeth not in TEETH_CHOICES:
            raise InputError(f"--teeth must be one of {TEETH_CHOICES}, got {teeth!r}")
        if lips not in LIPS_CHOICES:
            raise InputError(f"--lips must be one of {LIPS_CHOICES}, got {lips!r}")
        for option, value in (("--teeth", teeth), ("--lips", lips)):
            if value in ("contact", "slit") and material != "neo-hookean":
                raise InputError(f"{option} {value} needs --material neo-hookean (contact is in the nonlinear model)")
        if not voxel_mm > 0:
            raise InputError(f"--voxel-mm must be > 0, got {voxel_mm}")
        if voxel_mm < frame.spacing.min() - 1e-9:
            raise InputError(f"--voxel-mm {voxel_mm:g} is smaller than the CT's voxels "
                             f"({', '.join(f'{s:g}' for s in frame.spacing)} mm)")
        if margin_mm < 0:
            raise InputError("--margin-mm must be >= 0")
        self.plan, self.frame, self.h = plan, frame, float(voxel_mm)
        self.segment_labels = segment_labels    # the model's label map (/labels/volume) for `label = N` segments
        self.skin = np.asarray(skin, dtype=float)
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in names]
        self.moduli = dict(moduli) if moduli is not None else {n: 1.0 for n in SOFT_CLASSES}
        self.lo, shape = self._region(labels, names, np.asarray(free_vertex, dtype=bool), margin_mm)
        self.young, self.bone, self.label = coarsen(labels, names, frame, self.lo, self.h, shape, self.moduli)
        tissue = self.young > 0
        self.fixed_faces = fixed_faces
        kept = anchored_tissue(tissue, self.bone, fixed_faces)
        self.dropped = int(tissue.sum() - kept.sum())
        self.young = np.where(kept, self.young, 0.0)
        if not kept.any():
            raise InputError("the region of interest holds no soft tissue attached to bone")
        self._boundary_conditions(plan)
        self.bridging = self.thin_layer = self.hanging = 0
        if material == "neo-hookean":
            self._drop_bridging_elements(plan)
        self.teeth, self.lips = teeth, lips
        self.slip_normals = None
        if teeth in ("slip", "contact") or lips == "slit":
            if teeth_points is None or len(teeth_points) == 0:
                raise InputError(f"--teeth {teeth} / --lips {lips} needs the teeth: the model has no /bone/teeth flags "
                                 "and the plan no [[teeth]] region on its bone surface")
        self.contact_bonded = 0
        if teeth in ("slip", "contact"):
            self._slip_nodes(frame.to_grid(teeth_points))
        if teeth == "contact":
            self._bond_floating_contact()
        self.slit_node = self.slit_face = None
        self.slit_level = None
        if lips == "slit":
            anterior_q = np.asarray(anterior, dtype=float) @ frame.rotation
            self.slit_face, self.slit_level, self.slit_z_mm = lip_slit(self.young > 0, self.bone, self.lo, self.h,
                                                                        frame.to_grid(teeth_points), anterior_q)
            self.slit_node = self._slit_nodes()
        self.material = material
        self.fraction = 0.0      # the plan's fraction of the last solve (the nonlinear model goes on from it)
        if material == "neo-hookean":
            self.solver = VoxelHyperelastic(self.young, (self.h,) * 3, self.lo, poisson=poisson, comm=comm,
                                            contact=teeth == "contact", slit=self.slit_node)
        else:
            self.solver = VoxelElasticity(self.young, (self.h,) * 3, self.lo, poisson=poisson, comm=comm)
        self.solver.set_loads(slip_normals=self.slip_normals)

    def _slit_nodes(self):
        """The slit's nodes to duplicate: corners of slit faces all of whose tissue-tissue faces
        in the slit's plane are slit faces (the others, the slit's front inside the tissue, stay
        shared), not prescribed (bone, the region's faces)."""
        nez, ney, nex = self.young.shape
        k = self.slit_level
        tissue = self.young > 0
        fused = np.zeros((ney, nex), dtype=bool)
        if 0 < k < nez:
            fused = tissue[k - 1] & tissue[k] & ~self.slit_face
        face_nodes = voxels_to_nodes(self.slit_face[None])[0]          # (ny+1, nx+1) corners of slit faces
        front = voxels_to_nodes(fused[None])[0]
        nodes = np.zeros(self.tissue_node.shape, dtype=bool)
        nodes[k] = face_nodes & ~front
        return nodes & ~self.prescribed

    def _labels_at(self, points):
        """The label map's value at the CT voxel nearest each point (None without a map)."""
        if self.segment_labels is None:
            return None
        idx = self.frame.voxel_index(points)
        idx = np.clip(idx, 0, np.array(self.segment_labels.shape) - 1)
        return self.segment_labels[idx[:, 0], idx[:, 1], idx[:, 2]]

    def _segment_of(self, points):
        """Index of the first moving segment containing each point, -1 for none."""
        seg = np.full(len(points), -1, dtype=np.int64)
        labels = self._labels_at(points)
        for s, segment in enumerate(self.plan.segments):
            if segment.moves():
                seg[(seg < 0) & segment.contains(points, labels)] = s
        return seg

    def _region(self, labels, names, free_vertex, margin):
        frame = self.frame
        bone_ijk = np.argwhere(labels == names.index("bone"))          # (n, 3) z y x
        q_bone = bone_ijk[:, ::-1] * frame.spacing
        p_bone = frame.from_grid(q_bone)
        moving = self._segment_of(p_bone) >= 0
        if not moving.any():   # a plan that moves nothing: the model of its segments (its answer is zero)
            moving = np.zeros(len(q_bone), dtype=bool)
            segment_labels = self._labels_at(p_bone)
            for segment in self.plan.segments:
                moving |= segment.contains(p_bone, segment_labels)
        pts = [q_bone[moving]]
        if free_vertex.any():
            pts.append(frame.to_grid(self.skin[free_vertex]))
        pts = np.concatenate(pts)
        if len(pts) == 0:
            raise InputError("the plan's segments hold no bone and free no skin: no region of interest")
        ct_lo = -0.5 * frame.spacing
        ct_hi = (np.array(labels.shape[::-1]) - 0.5) * frame.spacing
        lo = np.maximum(pts.min(axis=0) - margin, ct_lo)
        hi = np.minimum(pts.max(axis=0) + margin, ct_hi)
        n = np.maximum(np.ceil((hi - lo) / self.h - 1e-9).astype(int), 1)
        n = MG_MULTIPLE * np.ceil(n / MG_MULTIPLE).astype(int)
        return lo, (int(n[2]), int(n[1]), int(n[0]))

    def node_points(self):
        """Grid-frame coordinates of all nodes (nnz, nny, nnx, 3)."""
        nz, ny, nx = (n + 1 for n in self.young.shape)
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        return self.lo + np.stack([i, j, k], axis=-1) * self.h

    def _boundary_conditions(self, plan):
        nez, ney, nex = self.young.shape
        k, j, i = np.nonzero(self.bone)
        centres = self.lo + (np.stack([i, j, k], axis=1) + 0.5) * self.h
        seg = np.full(self.young.shape, -1, dtype=np.int64)
        seg[k, j, i] = self._segment_of(self.frame.from_grid(centres))
        self.voxel_body = np.where(self.bone, seg, -2)      # bone voxels: segment, -1 fixed; -2 no bone
        self.bone_node = voxels_to_nodes(self.bone)
        self.node_segment = voxels_to_nodes(seg + 1, np.maximum) - 1     # -1 fixed bone (or no bone)
        self.tissue_node = voxels_to_nodes(self.young > 0)
        face = np.zeros(self.tissue_node.shape, dtype=bool)
        if self.fixed_faces:
            face[[0, -1]] = True
            face[:, [0, -1]] = True
            face[:, :, [0, -1]] = True
        self.prescribed = self.bone_node | face | ~self.tissue_node
        self.nfree_nodes = int((~self.prescribed).sum())

    def bridging_elements(self):
        """Tissue elements with bone nodes of two segments (or of a segment and the fixed bone)."""
        seg = np.where(self.bone_node, self.node_segment, -2)
        nez, ney, nex = self.young.shape
        lo = np.full(self.young.shape, np.iinfo(np.int64).max)
        hi = np.full(self.young.shape, -3)
        for a in hex8.CORNERS:
            s = seg[a[2]:a[2] + nez, a[1]:a[1] + ney, a[0]:a[0] + nex]
            lo = np.minimum(lo, np.where(s > -2, s, lo))
            hi = np.maximum(hi, s)
        return (self.young > 0) & (hi > -2) & (lo < hi)

    def thin_layer_elements(self, max_shear=None):
        """Tissue voxels in a layer between two bone bodies (segments, the fixed bone) that the
        plan shears by more than max_shear (-facepetsc_bridge_shear): layer thickness
        t = d_a + d_b - h (d_b the distance from the voxel's centre to the nearest voxel centre
        of body b; a one-voxel layer has t = h), the voxel between the two (the directions to
        their nearest voxels more than 120 degrees apart), and the bodies' relative move at the
        voxel at the plan's end |u_a - u_b| > max_shear t."""
        gamma = knob("facepetsc_bridge_shear") if max_shear is None else float(max_shear)
        layer = np.zeros(self.young.shape, dtype=bool)
        bodies = [b for b in np.unique(self.voxel_body) if b > -2]
        tissue = self.young > 0
        if gamma <= 0.0 or len(bodies) < 2 or not tissue.any():
            return layer
        kt = np.argwhere(tissue)                                           # (n, 3) k j i
        centres = self.lo + (kt[:, ::-1] + 0.5) * self.h                   # grid frame, x y z
        points = self.frame.from_grid(centres)
        near, move = {}, {}
        for b in bodies:
            dist, idx = ndimage.distance_transform_edt(self.voxel_body != b, sampling=self.h, return_indices=True)
            near[b] = (dist[tuple(kt.T)], (idx[:, kt[:, 0], kt[:, 1], kt[:, 2]].T - kt) * self.h)  # (n,), (n, 3) k j i
            move[b] = (np.zeros_like(points) if b < 0 else self.plan.segments[b].transform(points, 1.0) - points)
        hit = np.zeros(len(kt), dtype=bool)
        for ia, a in enumerate(bodies):
            for b in bodies[ia + 1:]:
                (da, va), (db, vb) = near[a], near[b]
                thickness = da + db - self.h
                apart = np.sum(va * vb, axis=1) < -0.5 * da * db
                sheared = np.linalg.norm(move[a] - move[b], axis=1) > gamma * thickness
                hit |= apart & sheared
        layer[tuple(kt[hit].T)] = True
        return layer

    def _drop_bridging_elements(self, plan):
        """The nonlinear model leaves out the tissue elements that bridge two bones moving
        relative to each other (bridging_elements): a voxel of tissue cannot follow both
        through a move larger than itself (at the occlusal plane and the cuts the plan
        inverts them), and the bones are separate bodies there; and the tissue of a thin
        layer between two such bones that the plan would shear beyond -facepetsc_bridge_shear
        (thin_layer_elements: the tissue between the upper and the lower teeth at 2 and 3 mm
        voxels); and the tissue the thin-layer rule leaves hanging (hanging_tissue: held by at
        most HANGING_FACES faces, within HANGING_ZONE voxels of the thin layer's voxels; not
        around the bridging elements alone, where it would take lip tissue at the skin at 4 mm).
        Counted in `bridging` (all three), `thin_layer` and `hanging` (the second and the third
        alone)."""
        bridging = self.bridging_elements()
        thin = self.thin_layer_elements() & ~bridging
        self.thin_layer = int(thin.sum())
        bridging |= thin
        if thin.any():
            near = ndimage.binary_dilation(thin, np.ones((3, 3, 3), bool), iterations=HANGING_ZONE)
            hanging = hanging_tissue((self.young > 0) & ~bridging, self.bone, near)
            self.hanging = int(hanging.sum())
            bridging |= hanging
        self.bridging = int(bridging.sum())
        if self.bridging:
            tissue = (self.young > 0) & ~bridging
            kept = anchored_tissue(tissue, self.bone, self.fixed_faces)
            self.dropped += int(tissue.sum() - kept.sum())
            self.young = np.where(kept, self.young, 0.0)
            if not kept.any():
                raise InputError("the region of interest holds no soft tissue attached to bone")
            self._boundary_conditions(plan)

    def _slip_nodes(self, teeth_q):
        """Tissue nodes on teeth voxels slide: only their normal motion is prescribed.

        Teeth voxels: bone voxels holding a teeth-flagged bone-surface vertex or
        within one voxel of one. The normal is the gradient of the bone fraction
        at the node (pointing out of the bone)."""
        cells = np.floor((teeth_q - self.lo) / self.h).astype(np.int64)
        shape = np.array(self.young.shape[::-1])
        cells = cells[np.all((cells >= 0) & (cells < shape), axis=1)]
        marks = np.zeros(self.young.shape, dtype=bool)
        marks[cells[:, 2], cells[:, 1], cells[:, 0]] = True
        teeth = ndimage.binary_dilation(marks, iterations=1) & self.bone
        other_bone = self.bone & ~teeth
        slip = voxels_to_nodes(teeth) & ~voxels_to_nodes(other_bone) & self.tissue_node
        face = self.prescribed & ~self.bone_node          # region faces and empty nodes stay fixed
        slip &= ~face
        fraction = voxels_to_nodes(self.bone.astype(float), np.add) / 8.0
        grad = np.stack(np.gradient(ndimage.gaussian_filter(fraction, 1.0)), axis=-1)[..., ::-1]  # x y z
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        normals = np.where(slip[..., None] & (norm > 0), -grad / np.maximum(norm, 1e-30), 0.0)
        slip &= norm[..., 0] > 0
        self.slip_node = slip
        self.prescribed = self.prescribed & ~slip
        self.slip_normals = normals
        self.nfree_nodes = int((~self.prescribed).sum())

    def _bond_floating_contact(self):
        """Tissue held only by teeth contact nodes would float once it separates (a singular
        tangent): a face-connected piece of tissue with no voxel face whose four nodes are all
        prescribed keeps its teeth nodes bonded. Counted in `contact_bonded` (nodes)."""
        p = self.prescribed
        tissue = self.young > 0
        anchor = np.zeros(tissue.shape, dtype=bool)
        for axis in range(3):
            for side in (0, 1):
                face = np.ones(tissue.shape, dtype=bool)
                for a in hex8.CORNERS:
                    if a[axis] == side:
                        face &= p[a[2]:a[2] + tissue.shape[0], a[1]:a[1] + tissue.shape[1], a[0]:a[0] + tissue.shape[2]]
                anchor |= face
        components, _ = ndimage.label(tissue)
        keep = np.unique(components[anchor & tissue])
        floating = tissue & ~np.isin(components, keep[keep > 0])
        bonded = voxels_to_nodes(floating) & self.slip_node
        self.contact_bonded = int(bonded.sum())
        if self.contact_bonded:
            self.slip_node = self.slip_node & ~bonded
            self.slip_normals = np.where(bonded[..., None], 0.0, self.slip_normals)
            self.prescribed = self.prescribed | bonded
            self.nfree_nodes = int((~self.prescribed).sum())

    def prescribed_values(self, fraction=1.0):
        """(nnz, nny, nnx, 3) grid-frame displacement of the bone nodes at `fraction` of the plan."""
        values = np.zeros(self.tissue_node.shape + (3,))
        q = self.node_points()
        for s, segment in enumerate(self.plan.segments):
            at = self.node_segment == s
            if at.any():
                p = self.frame.from_grid(q[at])
                values[at] = (segment.transform(p, fraction) - p) @ self.frame.rotation
        return values

    def solve(self, fraction=1.0):
        """Node displacement (grid frame) and skin displacement (file frame) at `fraction`."""
        slip = self.teeth in ("slip", "contact")
        if self.material == "neo-hookean":   # load increments from the last solve, the bones' exact map at each
            u = self.solver.solve_path(self.prescribed, self.prescribed_values, self.fraction, fraction,
                                       slip_values_at=self.prescribed_values if slip else None)
        else:
            with log_stage("facepetsc: assembly"):
                values = self.prescribed_values(fraction)
            u = self.solver.solve(self.prescribed, values, slip_values=values if slip else None)
        self.fraction = fraction
        with log_stage("facepetsc: output"):
            return u, self.skin_displacement(u)

    def skin_displacement(self, u, points=None):
        """(nv, 3) in the file's coordinates at the skin vertices (or `points`); 0 outside the region.
        With a slit, points below its plane (in voxels of index k >= the slit's level) take the
        slit nodes' copies (the lower lip's side)."""
        carries = self.tissue_node | self.bone_node
        points = self.skin if points is None else points
        out, inside = interpolate_nodes(u, carries, self.lo, self.h, self.frame, points)
        copies = self.solver.dup_nodes if self.slit_node is not None else ()
        if len(copies):
            other = self.copy_side_field(u)
            out_b, inside_b = interpolate_nodes(other, carries, self.lo, self.h, self.frame, points)
            below = np.floor((self.frame.to_grid(points)[:, 2] - self.lo[2]) / self.h) >= self.slit_level
            out = np.where(below[:, None], out_b, out)
            inside = np.where(below, inside_b, inside)
        if points is self.skin:
            self.skin_inside = inside
        return out

    def copy_side_field(self, u):
        """The node field the elements on the slit's +z side see: u with the slit's copies."""
        other = u.copy()
        d = self.solver.dup_nodes
        other[d[:, 0], d[:, 1], d[:, 2]] = self.solver.dup_state
        return other

    def destroy(self):
        self.solver.destroy()


def lip_slit(tissue, bone, lo, h, teeth_q, anterior_q, front_mm=FRONT_TEETH_MM):
    """The closed mouth's slit between the lips on the voxel grid: (faces (ney, nex) bool, the
    node level k of their plane, its z in mm (grid frame)).

    The front teeth are the teeth points (grid frame mm) within front_mm of the most anterior
    one (along anterior_q, the face's direction); the slit's plane lies halfway across the
    largest gap in z between them (between the upper and the lower incisal tips), at the node
    level nearest it. Its faces: at that level, between two tissue voxels, in front of the
    teeth (anterior of the front-most bone voxel of the two layers in that column) and
    within the front teeth's lateral extent: the plane between the incisal tips extended
    forward to the skin. None where the lips are apart (air between them at that level: an
    open slit needs no cut). Refused (one line) where the grid's z is not the head's vertical
    axis."""
    a = np.asarray(anterior_q, dtype=float)
    if abs(a[2]) > 0.3 or np.linalg.norm(a[:2]) == 0:
        raise InputError("--lips slit: the face's anterior direction lies along the CT's slice axis; the slit is "
                         "found on axial slices")
    a = np.array([a[0], a[1], 0.0]) / np.linalg.norm(a[:2])
    lateral = np.array([-a[1], a[0], 0.0])
    s = teeth_q @ a
    front = teeth_q[s >= s.max() - front_mm]
    z = np.sort(front[:, 2])
    if len(z) < 2:
        raise InputError("--lips slit: too few front teeth points to find the slit")
    gap = int(np.argmax(np.diff(z)))
    z_slit = 0.5 * (z[gap] + z[gap + 1])
    nez, ney, nex = tissue.shape
    level = int(np.clip(np.rint((z_slit - lo[2]) / h), 1, nez - 1))
    j, i = np.meshgrid(np.arange(ney), np.arange(nex), indexing="ij")
    centre = np.stack([lo[0] + (i + 0.5) * h, lo[1] + (j + 0.5) * h, np.zeros_like(i, dtype=float)], axis=-1)
    along, across = centre @ a, centre @ lateral
    side = front @ lateral
    faces = tissue[level - 1] & tissue[level]
    faces &= (across >= side.min() - 0.5 * h) & (across <= side.max() + 0.5 * h)
    near_bone = bone[max(level - 2, 0):level + 2].any(axis=0)        # the incisors above and below the slit
    # per column of the lateral axis: in front of its front-most bone voxel (columns without bone: none)
    lateral_index = np.rint((across - across.min()) / h).astype(np.int64)
    bone_front = np.full(lateral_index.max() + 1, np.inf)
    np.minimum.at(bone_front, lateral_index[near_bone], -along[near_bone])
    faces &= -along < bone_front[lateral_index]
    return faces, level, float(z_slit)     # no face: the lips are apart on this grid (air between them)


def interpolate_nodes(u, carries, lo, h, frame, points):
    """Trilinear interpolation of a node field u (grid frame) at points (file frame).

    The weights are renormalised over the nodes that carry material (carries);
    returns (values (n, 3) in the file frame, inside (n,) bool); 0 outside the grid."""
    g = (frame.to_grid(points) - lo) / h
    shape = np.array(u.shape[:3][::-1]) - 1                       # voxels along x, y, z
    inside = np.all((g >= 0) & (g <= shape), axis=1)
    cell = np.clip(np.floor(g).astype(np.int64), 0, shape - 1)
    w = hex8.interpolation_weights(np.clip(g - cell, 0.0, 1.0))    # (n, 8)
    corners = cell[:, None, :] + hex8.CORNERS                      # (n, 8, 3) x y z
    zc, yc, xc = corners[..., 2], corners[..., 1], corners[..., 0]
    w = np.where(carries[zc, yc, xc], w, 0.0)
    total = w.sum(axis=1, keepdims=True)
    w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    values = np.einsum("na,nac->nc", w, u[zc, yc, xc])
    # a point whose voxel has no material at its corners (skin bridging a gap
    # of air, e.g. the mouth slit): the nearest node with material, within 2 voxels
    lost = np.flatnonzero(inside & (total[:, 0] == 0))
    if lost.size:
        dist, nearest = ndimage.distance_transform_edt(~carries, return_indices=True)
        node = np.clip(np.rint(g[lost]).astype(np.int64), 0, shape)[:, ::-1]            # z y x
        kz, ky, kx = node[:, 0], node[:, 1], node[:, 2]
        near = dist[kz, ky, kx] <= 2.0
        at = nearest[:, kz, ky, kx]
        values[lost[near]] = u[at[0, near], at[1, near], at[2, near]]
        total[lost[near]] = 1.0
    out = values @ frame.rotation.T
    inside &= total[:, 0] > 0
    out[~inside] = 0.0
    return out, inside
