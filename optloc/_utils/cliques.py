"""Maximal cliques in neighbourhoods: the Case 2.2 builder and fang2020 Assumption 1 both need them.

Sets of local indices are bit masks (Python ints): a neighbourhood has a few
dozen nodes, and mask operations are several times faster than sets (and
than ``networkx.find_cliques`` on subgraph views).
"""

from __future__ import annotations

__all__ = ["neighbourhood_cliques", "adjacency_sets"]


def neighbourhood_cliques(adj_sets: list, nbrs: list) -> list:
    """Maximal cliques of the graph induced on ``nbrs`` (Bron-Kerbosch with pivot).

    ``adj_sets[u]`` is the set of neighbours of ``u``; cliques are sorted lists.

    Examples
    --------
    >>> adj = [{1, 2, 3}, {0, 2}, {0, 1}, {0}]
    >>> sorted(neighbourhood_cliques(adj, [1, 2, 3]))
    [[1, 2], [3]]
    """
    masks = _masks(adj_sets, nbrs)
    return [sorted(nbrs[k] for k in r) for r in _bron_kerbosch(masks, (1 << len(nbrs)) - 1, 0)]


def adjacency_sets(net) -> list:
    """Neighbour sets of every node of a :class:`~optloc.network.Network` (edges taken undirected)."""
    adj = net.adjacency
    if net.directed:
        adj = ((adj + adj.T) > 0).tocsr()
        adj.sort_indices()
    return [set(adj.indices[adj.indptr[u] : adj.indptr[u + 1]].tolist()) for u in range(net.n)]


def _masks(adj_sets: list, nbrs: list) -> list:
    """Adjacency within ``nbrs`` as one bit mask per member."""
    where = {u: k for k, u in enumerate(nbrs)}
    masks = []
    for u in nbrs:
        m = 0
        for v in adj_sets[u]:
            k = where.get(v)
            if k is not None:
                m |= 1 << k
        masks.append(m)
    return masks


def _bron_kerbosch(masks: list, p: int, x: int) -> list:
    """Maximal cliques (lists of local indices) within candidates ``p``, excluding extensions by ``x``."""
    found: list = []

    def expand(r: list, p: int, x: int) -> None:
        if not p and not x:
            found.append(r)
            return
        px, best, pivot = p | x, -1, 0
        while px:  # pivot: the node with most neighbours in p
            low = px & -px
            k = low.bit_length() - 1
            px ^= low
            c = (masks[k] & p).bit_count()
            if c > best:
                best, pivot = c, k
        cand = p & ~masks[pivot]
        while cand:
            low = cand & -cand
            k = low.bit_length() - 1
            cand ^= low
            expand(r + [k], p & masks[k], x & masks[k])
            p &= ~low
            x |= low

    expand([], p, x)
    return found
