"""Master/slave partition of the ERLS coordinates for the Craig-Bampton reduction.

x = [q; u] (n = n_q + n_u).  Masters x_m = [q; u_m] (paper eq. 4), u_m given as data
(``Mechanism.masters``: ``{link, point, dofs: [x|y|theta]}``, the paper's eq. 18 mapped to
our nodes); slaves x_s = u_s = the remaining elastic dofs.  Ordering: u_m in the order of
the master list (dofs in the listed order), u_s in increasing u index.

Ownership (used by R(q, q*) of eq. 6, method notes sec. 3): an elastic dof belongs to the
link of its node; the translations shared by the coincident nodes of an internal joint are
owned by the *first link listed in the joint*, i.e. the link whose node is P's column
representative (``mechanism._number``).  R rotates a slave translation pair by the rotation
of its owner link since q*.

A translation pair (x, y of one node) must stay on one side (both master or both slave):
R rotates pairs.  Fixed dofs (ground translations, ERLS rotations) cannot be masters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexobs_core.model.mechanism import Mechanism

_COMP = {"x": 0, "y": 1, "theta": 2}
_COMP_NAME = ("x", "y", "theta")


class PartitionError(ValueError):
    """A master specification is invalid (unknown dof, fixed dof, split pair, duplicate)."""


def u_owner_info(mech: Mechanism):
    """For every elastic dof: (representative node, component, owner link, shared flag).

    The representative node is the node of the owner link (first link of a joint for shared
    joint translations; the only node otherwise).
    """
    n_u = mech.n_u
    node = np.full(n_u, -1)
    comp = np.full(n_u, -1)
    shared = np.zeros(n_u, bool)
    for c in range(n_u):
        rows = np.nonzero(mech.P[:, c])[0]
        node[c], comp[c] = divmod(int(rows[0]), 3)
        shared[c] = rows.size > 1
    # shared translations: the representative is the first link's node of the joint
    for j in mech.joints:
        if j.ground:
            continue
        n0 = mech.node_at(j.links[0], j.point)
        for k in (0, 1):
            c = mech.udof(n0, k)
            if c >= 0:
                node[c], comp[c] = n0, k
    owner = mech.node_link[node]
    return node, comp, owner, shared


@dataclass
class Partition:
    """Index bookkeeping of the master/slave split (see module docstring)."""

    n_q: int
    n_u: int
    master_u: np.ndarray      # indices in u of the elastic masters (m_u)
    slave_u: np.ndarray       # indices in u of the slaves (s)
    master_names: list[str]
    u_node: np.ndarray        # representative node per u dof
    u_comp: np.ndarray        # 0 x, 1 y, 2 theta per u dof
    u_owner: np.ndarray       # owner link per u dof
    u_shared: np.ndarray      # shared joint translation?
    slave_pairs: np.ndarray   # (n_pairs, 2) positions in slave_u of (x, y) of one node

    @property
    def m(self) -> int:
        return self.n_q + len(self.master_u)

    @property
    def s(self) -> int:
        return len(self.slave_u)

    @property
    def x_master(self) -> np.ndarray:
        """Indices in x of the masters [q; u_m]."""
        return np.r_[np.arange(self.n_q), self.n_q + self.master_u].astype(int)

    @property
    def x_slave(self) -> np.ndarray:
        return (self.n_q + self.slave_u).astype(int)


def dof_name(mech: Mechanism, link: str, point: str, comp: str) -> str:
    return f"{comp}_{point}@{link}"


def make_partition(mech: Mechanism, masters: list[dict] | None = None) -> Partition:
    """Partition from a master list (default ``mech.masters``); validated."""
    masters = mech.masters if masters is None else masters
    node, comp, owner, shared = u_owner_info(mech)
    mu, names = [], []
    for i, md in enumerate(masters):
        try:
            link, point, dofs = md["link"], md["point"], list(md["dofs"])
        except (KeyError, TypeError):
            raise PartitionError(f"masters[{i}]: needs link, point, dofs; got {md!r}") from None
        nd = mech.node_at(link, point)
        for d in dofs:
            if d not in _COMP:
                raise PartitionError(f"masters[{i}]: dof must be x, y or theta, got {d!r}")
            k = mech.udof(nd, _COMP[d])
            if k < 0:
                raise PartitionError(f"masters[{i}]: {d} of {link} at {point} is fixed "
                                     "(ground or ERLS dof) and cannot be a master")
            if k in mu:
                raise PartitionError(f"masters[{i}]: {d} of {link} at {point} listed twice "
                                     "(a shared joint translation is one dof)")
            mu.append(k)
            names.append(dof_name(mech, link, point, d))
    mu_a = np.array(mu, int)
    su = np.array([k for k in range(mech.n_u) if k not in set(mu)], int)
    # translation pairs stay together
    pos = {int(k): i for i, k in enumerate(su)}
    pairs = []
    for k in range(mech.n_u):
        if comp[k] != 0:
            continue
        ky = mech.udof(int(node[k]), 1)
        if (k in pos) != (ky in pos):
            raise PartitionError(f"the x and y translations of {mech.u_labels[k]} must both be "
                                 "masters or both slaves (R(q, q*) rotates pairs)")
        if k in pos:
            pairs.append((pos[k], pos[ky]))
    return Partition(mech.n_q, mech.n_u, mu_a, su, names, node, comp, owner, shared,
                     np.array(pairs, int).reshape(-1, 2))
