"""METIS partition of the triangles (their dual graph: shared edges)."""
import numpy as np
import pymetis

from facepetsc import mesh as meshlib


def dual_graph(triangles):
    """CSR (xadj, adjncy) of triangles adjacent through an edge."""
    _, tri_edges = meshlib.edges(triangles)
    nt = len(tri_edges)
    owner = np.repeat(np.arange(nt), 3)
    order = np.argsort(tri_edges.ravel(), kind="stable")
    e_sorted = tri_edges.ravel()[order]
    t_sorted = owner[order]
    # interior edges appear exactly twice, consecutively after sorting
    pair = np.flatnonzero(e_sorted[1:] == e_sorted[:-1])
    a, b = t_sorted[pair], t_sorted[pair + 1]
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    xadj = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=nt))])
    return xadj, dst


def partition_triangles(triangles, nparts):
    """Partition id (0..nparts-1) of each triangle; METIS when nparts > 1."""
    nt = len(triangles)
    if nparts <= 1 or nt == 0:
        return np.zeros(nt, dtype=np.int64)
    if nt < nparts:
        return np.arange(nt, dtype=np.int64) % nparts
    xadj, adjncy = dual_graph(triangles)
    graph = pymetis.CSRAdjacency(xadj, adjncy) if hasattr(pymetis, "CSRAdjacency") else None
    if graph is not None:
        _, parts = pymetis.part_graph(nparts, graph)
    else:  # older pymetis
        _, parts = pymetis.part_graph(nparts, xadj=xadj, adjncy=adjncy)
    parts = np.asarray(parts, dtype=np.int64)
    # METIS may leave a part empty on tiny or disconnected graphs; keep every rank busy
    for p in range(nparts):
        if not np.any(parts == p):
            biggest = np.argmax(np.bincount(parts, minlength=nparts))
            members = np.flatnonzero(parts == biggest)
            parts[members[len(members) // 2:]] = p
    return parts
