# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""Loops compiled: the field repair's (agent/planner.py, ``Planner.repair``) and a committed run's tube check
(agent/commit.py).

Each function gives exactly what the Python code it stands in for in agent/planner.py gives
(``Planner._subtrees_numpy``, ``Planner._search_graph_numpy``, ``encode_hops``; ``search``, scipy's Dijkstra on
that graph with ``_first_popped``'s next states), so a repaired field is the same to the last bit whichever code
made it (a test holds the two to each other; the numpy code is what runs from a source tree that was never built). What the numpy code
pays for is the number of its steps, not their size: the subtree walk is one step per level of the Dijkstra tree,
hundreds of levels of a few states each, and the search's graph is gathered through a dozen temporaries of the
redone states' edges. Here each is one pass.
"""

from libc.math cimport hypot, signbit, sqrt

import numpy as np

cdef unsigned char NO_HOP = 255
cdef float INF = float("inf")


def subtrees(const int[::1] rev_ptr, const int[::1] rev_idx, const int[::1] fwd_ptr, const int[::1] fwd_idx,
             const unsigned char[::1] hop, const unsigned char[::1] mask, const long long[::1] seeds):
    """The seeds and every state whose next-state chain reaches one, breadth first from the seeds, each state's
    children in the order of its reverse edges (a child: a predecessor not in ``mask`` whose hop leads here)."""
    cdef Py_ssize_t n = hop.shape[0]
    out = np.empty(n + seeds.shape[0], np.int64)
    cdef long long[::1] o = out
    cdef Py_ssize_t head = 0, tail = 0, i, e, f, p
    cdef unsigned char h
    for i in range(seeds.shape[0]):
        o[tail] = seeds[i]
        tail += 1
    while head < tail:
        f = o[head]
        head += 1
        for e in range(rev_ptr[f], rev_ptr[f + 1]):
            p = rev_idx[e]
            h = hop[p]
            if h != NO_HOP and not mask[p] and fwd_idx[fwd_ptr[p] + h] == f:
                o[tail] = p
                tail += 1
    return out[:tail].copy()


def search_graph(const int[::1] rev_ptr, const int[::1] rev_idx, const double[::1] rev_cost,
                 const int[::1] fwd_ptr, const int[::1] fwd_idx, const long long[::1] redo,
                 const float[::1] cost, const unsigned char[::1] mask, double offset):
    """The graph the repair's Dijkstra runs on: (data, columns, row pointers, nodes). Nodes: the redone states,
    then the known states (a finite cost, not in ``mask``) they have a forward edge to, ascending; row r holds
    the reverse edges of node r whose source is a redone state (column: its place in ``redo``), in the lattice's
    order; a last row, the virtual source, has an edge to each of those known states weighing its cost plus
    ``offset``."""
    cdef Py_ssize_t n = cost.shape[0], nr = redo.shape[0], i, e, s, t, r, nb = 0, m, total = 0, k = 0
    cdef int src
    mark_arr = np.zeros(n, np.uint8)
    cdef unsigned char[::1] mark = mark_arr
    local_arr = np.full(n, -1, np.int32)
    cdef int[::1] local = local_arr
    for i in range(nr):
        local[redo[i]] = <int>i
    for i in range(nr):
        s = redo[i]
        for e in range(fwd_ptr[s], fwd_ptr[s + 1]):
            t = fwd_idx[e]
            if not mark[t] and not mask[t] and cost[t] < INF:
                mark[t] = 1
                nb += 1
    border_arr = np.empty(nb, np.int64)
    cdef long long[::1] border = border_arr
    nb = 0
    for i in range(nr):
        s = redo[i]
        for e in range(fwd_ptr[s], fwd_ptr[s + 1]):
            t = fwd_idx[e]
            if mark[t] == 1:
                mark[t] = 2
                border[nb] = t
                nb += 1
    border_arr.sort()
    m = nr + nb
    nodes_arr = np.empty(m, np.int64)
    cdef long long[::1] nodes = nodes_arr
    for i in range(nr):
        nodes[i] = redo[i]
    for i in range(nb):
        nodes[nr + i] = border[i]
    for r in range(m):
        total += rev_ptr[nodes[r] + 1] - rev_ptr[nodes[r]]
    data_arr = np.empty(total + nb, np.float64)
    cols_arr = np.empty(total + nb, np.int32)
    indptr_arr = np.empty(m + 2, np.int64)
    cdef double[::1] data = data_arr
    cdef int[::1] cols = cols_arr
    cdef long long[::1] indptr = indptr_arr
    indptr[0] = 0
    for r in range(m):
        for e in range(rev_ptr[nodes[r]], rev_ptr[nodes[r] + 1]):
            src = local[rev_idx[e]]
            if src >= 0:
                data[k] = rev_cost[e]
                cols[k] = src
                k += 1
        indptr[r + 1] = k
    for i in range(nb):
        data[k] = <double>cost[border[i]] + offset
        cols[k] = <int>(nr + i)
        k += 1
    indptr[m + 1] = k
    return data_arr[:k], cols_arr[:k], indptr_arr, nodes_arr


def search(const int[::1] rev_ptr, const int[::1] rev_idx, const double[::1] rev_cost,
           const int[::1] fwd_ptr, const int[::1] fwd_idx, const long long[::1] redo,
           float[::1] cost, const unsigned char[::1] mask, double offset, double w_min, double w_max):
    """The repair's Dijkstra over the states ``redo`` (cost inf now), on the lattice's own arrays: what scipy's
    Dijkstra gives on ``search_graph``'s graph, without building it, and with buckets for a heap. Seeds: the
    known states (finite cost, not in ``mask``) a redone state has a forward edge to, at their cost plus
    ``offset`` (so that no seed weighs 0), numbered after the redone ones in ascending order.

    The buckets are half the lightest edge (``w_min``) wide, so an edge always leads out of its state's bucket:
    a state is final when its bucket comes up, whatever the order inside it (Dial's algorithm), and the costs
    are scipy's float64 sums exactly (a state's cost is the least over its edges of the sum the search forms,
    whichever order it forms them in). Of the states a best cost comes through, the next state is the one
    scipy's heap pops first: the nearer, and of two as near the later node (it pops (-distance, node) pairs,
    largest first). Writes the costs reached into ``cost`` and gives (the states reached, their next states),
    or None where an edge would leave the buckets' ring (weights that do not fit; the caller then asks scipy).

    No scratch the lattice's size: while it runs, a redone state's cost holds its number, negated (-1 for the
    first; costs are never negative), and no other state's cost is written (a repaired field maps the unblocked
    one copy-on-write, so a page written is a page copied); ``cost`` is whole again when it returns, or raises."""
    cdef Py_ssize_t nr = redo.shape[0], i, e, s, t, nb = 0, m, got = 0, cand = 0, sp = 0, k, kk, nring, q, edges = 0
    cdef int l, r, head, pending = 0, n_ent = 0
    cdef double nd, d0, inv_w, dr
    cdef float c
    cdef bint ok = True
    if nr >= (1 << 24):
        return None  # numbers a float32 cannot hold exactly
    for i in range(nr):
        s = redo[i]
        edges += fwd_ptr[s + 1] - fwd_ptr[s]
    # everything allocated before a cost is touched: the seeds are at most the redone states' edges
    border_arr = np.empty(edges, np.int64)
    nodes_arr = np.empty(nr + edges, np.int64)
    dist_arr = np.empty(nr + edges, np.float64)
    pred_arr = np.full(nr, -1, np.int32)
    done_arr = np.zeros(nr + edges, np.uint8)
    # the buckets: a ring of singly linked lists of entries (a state and the next entry); one entry per seed and
    # per improvement, and an edge into a redone state improves it once at most
    inv_w = 2.0 / w_min
    nring = <Py_ssize_t>(w_max * inv_w) + 3
    ring_arr = np.full(nring, -1, np.int32)
    ent_node_arr = np.empty(2 * edges, np.int32)
    ent_next_arr = np.empty(2 * edges, np.int32)
    reached_arr = np.empty(nr, np.int64)
    nxt_arr = np.empty(nr, np.int64)
    cdef long long[::1] border = border_arr
    cdef long long[::1] nodes = nodes_arr
    cdef double[::1] dist = dist_arr
    cdef int[::1] pred = pred_arr
    cdef unsigned char[::1] done = done_arr
    cdef int[::1] ring = ring_arr
    cdef int[::1] ent_node = ent_node_arr
    cdef int[::1] ent_next = ent_next_arr
    cdef long long[::1] reached = reached_arr
    cdef long long[::1] nxt = nxt_arr
    cdef int[::1] order
    try:
        for i in range(nr):
            cost[redo[i]] = -<float>(i + 1)
            dist[i] = INF
        for i in range(nr):  # the seeds: a finite cost, not negated (not a redone state), not in the mask
            s = redo[i]
            for e in range(fwd_ptr[s], fwd_ptr[s + 1]):
                t = fwd_idx[e]
                c = cost[t]
                if not signbit(c) and c < INF and not mask[t]:
                    border[cand] = t
                    cand += 1
        border_arr[:cand].sort()  # each once, ascending (no mark written: a seed's page is not the field's to copy)
        for i in range(cand):
            if i == 0 or border[i] != border[i - 1]:
                border[nb] = border[i]
                nb += 1
        m = nr + nb
        for i in range(nr):
            nodes[i] = redo[i]
        for i in range(nb):
            nodes[nr + i] = border[i]
            dist[nr + i] = <double>cost[border[i]] + offset
        order_arr = np.argsort(dist_arr[nr:m], kind="stable").astype(np.int32) + <int>nr  # the seeds by cost
        order = order_arr
        if nb:
            d0 = dist[order[0]]
            k = 0
            while ok:
                q = k % nring
                while sp < nb and <Py_ssize_t>((dist[order[sp]] - d0) * inv_w) <= k:  # this bucket's seeds
                    ent_node[n_ent] = order[sp]
                    ent_next[n_ent] = ring[q]
                    ring[q] = n_ent
                    n_ent += 1
                    pending += 1
                    sp += 1
                while ring[q] >= 0:
                    head = ring[q]
                    ring[q] = ent_next[head]
                    pending -= 1
                    r = ent_node[head]
                    if done[r]:
                        continue  # met again: it was final the first time
                    done[r] = 1
                    dr = dist[r]
                    s = nodes[r]
                    for e in range(rev_ptr[s], rev_ptr[s + 1]):
                        c = cost[rev_idx[e]]
                        if not c < 0:
                            continue  # only redone states are searched
                        l = <int>(-c) - 1
                        nd = dr + rev_cost[e]
                        if nd == dist[l]:  # as good as the best so far: scipy's heap keeps the first popped
                            head = pred[l]
                            if dr < dist[head] or (dr == dist[head] and r > head):
                                pred[l] = r
                        elif nd < dist[l]:
                            dist[l] = nd
                            pred[l] = r
                            kk = <Py_ssize_t>((nd - d0) * inv_w)
                            if kk <= k or kk - k >= nring:
                                ok = False
                                break
                            ent_node[n_ent] = l
                            ent_next[n_ent] = ring[kk % nring]
                            ring[kk % nring] = n_ent
                            n_ent += 1
                            pending += 1
                    if not ok:
                        break
                if pending == 0:
                    if sp == nb:
                        break
                    k = <Py_ssize_t>((dist[order[sp]] - d0) * inv_w)  # on to the next seed's bucket
                else:
                    k += 1
    finally:  # the redone states' costs back (inf on entry), whatever happened; what was found is written below
        for i in range(nr):
            cost[redo[i]] = INF
    if not ok:
        return None
    for i in range(nr):
        if dist[i] < INF:
            cost[redo[i]] = <float>(dist[i] - offset)
            reached[got] = redo[i]
            nxt[got] = nodes[pred[i]]
            got += 1
    return reached_arr[:got], nxt_arr[:got]


def encode_hops(const int[::1] fwd_ptr, const int[::1] fwd_idx, const long long[::1] states,
                const long long[::1] nxt):
    """The hop (first edge among each state's forward edges) to its ``nxt`` state; 255 where ``nxt`` < 0. Gives
    (hops, -1) or (partial hops, the first state whose next state is not a successor)."""
    cdef Py_ssize_t i, e, s
    out = np.full(states.shape[0], NO_HOP, np.uint8)
    cdef unsigned char[::1] hop = out
    for i in range(states.shape[0]):
        if nxt[i] < 0:
            continue
        s = states[i]
        for e in range(fwd_ptr[s], fwd_ptr[s + 1]):
            if fwd_idx[e] == nxt[i]:
                hop[i] = <unsigned char>(e - fwd_ptr[s])
                break
        else:
            return out, s
    return out, -1


def polyline_distance(double q0, double q1, const double[:, ::1] pts, Py_ssize_t k, double frac, bint interp):
    """Distance from (q0, q1) to the polyline through ``pts[0..k]`` and, with ``interp``, a last point ``frac``
    of the way from ``pts[k]`` to ``pts[k + 1]`` (agent/commit.py's ``_polyline_distance``, which checks a
    committed run's tube: the same arithmetic in the same order, so the same bits; at least two points)."""
    cdef Py_ssize_t n = k + 1 + (1 if interp else 0), i
    cdef double ax, ay, bx, by, ex, ey, L2, u, dx, dy, dd, best = INF
    for i in range(n - 1):
        ax = pts[i, 0]
        ay = pts[i, 1]
        if interp and i == k:
            bx = pts[k, 0] + frac * (pts[k + 1, 0] - pts[k, 0])
            by = pts[k, 1] + frac * (pts[k + 1, 1] - pts[k, 1])
        else:
            bx = pts[i + 1, 0]
            by = pts[i + 1, 1]
        ex = bx - ax
        ey = by - ay
        L2 = ex * ex + ey * ey
        if L2 < 1e-18:
            L2 = 1e-18
        u = ((q0 - ax) * ex + (q1 - ay) * ey) / L2
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        dx = ax + u * ex - q0
        dy = ay + u * ey - q1
        dd = dx * dx + dy * dy
        if dd != dd:
            return dd  # NaN, as numpy's min gives
        if dd < best:
            best = dd
    return sqrt(best)


def clip_box(const double[:, ::1] normals, const double[::1] offsets, double xmin, double ymin, double xmax,
             double ymax):
    """The box [xmin, xmax] x [ymin, ymax] clipped by every half-plane ``n·p <= o`` in turn (agent/bvc.py's
    ``_clip_convex``, Sutherland-Hodgman, one plane after the other, the same arithmetic: the same bits): the
    vertices (m, 2), counter-clockwise; fewer than three rows when nothing is left; None in the rounding case
    numpy should decide (a convex polygon's vertices change sides at most twice). For drawing a cell."""
    cdef Py_ssize_t k = normals.shape[0], cap = 2 * (4 + k) + 4, m = 4, j, a, b, q
    buf = np.empty((2, cap, 2), np.float64)
    val_arr = np.empty(cap, np.float64)
    cdef double[:, :, ::1] v = buf
    cdef double[::1] val = val_arr
    cdef int cur = 0, nxt
    cdef double n0, n1, o, t
    cdef bint all_in, any_in, ia, ib
    v[0, 0, 0] = xmin
    v[0, 0, 1] = ymin
    v[0, 1, 0] = xmax
    v[0, 1, 1] = ymin
    v[0, 2, 0] = xmax
    v[0, 2, 1] = ymax
    v[0, 3, 0] = xmin
    v[0, 3, 1] = ymax
    for j in range(k):
        n0 = normals[j, 0]
        n1 = normals[j, 1]
        o = offsets[j]
        all_in = True
        any_in = False
        for a in range(m):
            val[a] = (v[cur, a, 0] * n0 + v[cur, a, 1] * n1) - o
            if val[a] <= 0.0:
                any_in = True
            else:
                all_in = False
        if all_in:
            continue
        if not any_in:
            return buf[0, :0].copy()
        nxt = 1 - cur
        q = 0
        for a in range(m):
            b = a + 1
            if b == m:
                b = 0
            ia = val[a] <= 0.0
            ib = val[b] <= 0.0
            if q + 2 > cap:
                return None  # more crossings than a convex polygon has (rounding on a sliver): numpy decides
            if ia:
                v[nxt, q, 0] = v[cur, a, 0]
                v[nxt, q, 1] = v[cur, a, 1]
                q += 1
            if ia != ib:
                t = val[a] / (val[a] - val[b])
                v[nxt, q, 0] = v[cur, a, 0] + t * (v[cur, b, 0] - v[cur, a, 0])
                v[nxt, q, 1] = v[cur, a, 1] + t * (v[cur, b, 1] - v[cur, a, 1])
                q += 1
        cur = nxt
        m = q
        if m < 3:  # nothing left to clip
            break
    return buf[cur, :m].copy()


def aim_samples(const double[::1] x, const double[::1] y, Py_ssize_t progress, const double[::1] marks,
                double aim_length):
    """The samples of a path (offsets from ``progress``) that agent/makeway.py's ``aim_points`` picks: for each
    mark (an arc length ahead, ascending), the first sample at least that far along the path from ``progress``,
    and the path's last sample when the rest of it is shorter than ``aim_length``; ascending, no repeats. The
    arc is numpy's running sum of the samples' ``hypot`` steps, added in the same order (the same bits)."""
    cdef Py_ssize_t n = x.shape[0] - progress, i = 0, j = 0, m = marks.shape[0], q = 0
    out = np.empty(m + 1, np.int64)
    cdef long long[::1] o = out
    cdef double arc = 0.0
    if n <= 0:
        return out[:0]
    while True:  # sample i is where every mark not yet found that its arc reaches is found
        while j < m and marks[j] <= arc:
            if q == 0 or o[q - 1] != i:
                o[q] = i
                q += 1
            j += 1
        if j >= m or i + 1 >= n:
            break
        i += 1
        arc = arc + hypot(x[progress + i] - x[progress + i - 1], y[progress + i] - y[progress + i - 1])
    while arc < aim_length and i + 1 < n:  # the last sample counts when the rest of the path is shorter
        i += 1
        arc = arc + hypot(x[progress + i] - x[progress + i - 1], y[progress + i] - y[progress + i - 1])
    if arc < aim_length and (q == 0 or o[q - 1] != n - 1):
        o[q] = n - 1
        q += 1
    return out[:q]
