"""PyTorch re-implementations of the original DeepReach loops: the peers of ``benchmarks.peer_torch``.

Written after DeepReach (Bansal & Tomlin) and its verification code (Lin & Bansal), both
MIT licence, for timing against reachjax on the same machine in the same process:

- ``SingleBVPNet``: the SIREN as DeepReach builds it (``net.net.{i}.0`` linear layers,
  ``sin(30 z)`` after all but the last), so a shipped ``.pth`` state dict loads directly;
- ``multivehicle_rollout``: the verification simulator's closed loop. Per step: the network
  on ``(t, (x - mean) / var)`` with a ``requires_grad`` input, ``torch.autograd.grad`` of the
  summed output, ``dV/dx`` in real units, controls ``omega_max * sign(dV/dtheta_i)``, an Euler
  step, the angle wrap, and the running minimum of the pairwise-distance target;
- ``Dubins3DTrainStep``: one Adam step on the HJB-VI loss of ``reachjax.training.losses.pde_loss``
  (``sum |max(dV/dt - H, V - l)|`` in real units) with ``create_graph=True`` double
  backpropagation, as DeepReach's training loop does.

Needs torch (the ``bench-torch`` extra); ``benchmarks.peer_torch`` imports this module only
when torch is present. reachjax never imports it.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn

OMEGA_0 = 30.0


class Sine(nn.Module):
    def forward(self, z):
        return torch.sin(OMEGA_0 * z)


class FCBlock(nn.Module):
    """``in -> hidden (x num_hidden_layers + 1) -> 1``; the layout of DeepReach's ``modules.FCBlock``."""

    def __init__(self, in_features: int, hidden: int, num_hidden_layers: int, out_features: int = 1):
        super().__init__()
        layers = [nn.Sequential(nn.Linear(in_features, hidden), Sine())]
        layers += [nn.Sequential(nn.Linear(hidden, hidden), Sine()) for _ in range(num_hidden_layers)]
        layers.append(nn.Sequential(nn.Linear(hidden, out_features)))
        self.net = nn.Sequential(*layers)

    def forward(self, coords):
        return self.net(coords)


class SingleBVPNet(nn.Module):
    """DeepReach's value network wrapper: state-dict keys ``net.net.{i}.0.{weight,bias}``."""

    def __init__(self, in_features: int, hidden: int, num_hidden_layers: int):
        super().__init__()
        self.net = FCBlock(in_features, hidden, num_hidden_layers)

    def forward(self, coords):
        return self.net(coords)


def siren_from_state_dict(state_dict) -> SingleBVPNet:
    """A ``SingleBVPNet`` holding a DeepReach state dict (sizes read from its tensors)."""
    n = len([k for k in state_dict if k.endswith(".weight")])
    first = state_dict["net.net.0.0.weight"]
    net = SingleBVPNet(first.shape[1], first.shape[0], n - 2)
    net.load_state_dict(state_dict)
    return net


def load_siren(path, device: str = "cpu") -> SingleBVPNet:
    """``siren_from_state_dict`` of a ``.pth`` file (tensors only: ``weights_only=True``), on ``device``."""
    return siren_from_state_dict(torch.load(path, map_location="cpu", weights_only=True)).to(device)


def siren_from_flax(params, device: str = "cpu") -> SingleBVPNet:
    """A ``SingleBVPNet`` with the weights of reachjax's flax SIREN parameters (kernels transposed), on ``device``."""
    layers = params["params"]
    state_dict = {}
    for i in range(len(layers)):
        layer = layers[f"dense_{i}"]
        state_dict[f"net.net.{i}.0.weight"] = torch.tensor(np.asarray(layer["kernel"], np.float32).T.copy())
        state_dict[f"net.net.{i}.0.bias"] = torch.tensor(np.asarray(layer["bias"], np.float32))
    return siren_from_state_dict(state_dict).to(device)


def _device_of(net: nn.Module):
    """The device holding ``net``'s parameters (every tensor of a loop is made there)."""
    return next(net.parameters()).device


def wrap_angle(a):
    """Floor-mod wrap to ``[-pi, pi)``."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def multivehicle_target(x):
    """``min over car pairs of norm(p_i - p_j) - R``, without ``R`` (added by the caller)."""
    pos = x[:, :6].reshape(-1, 3, 2)
    dists = [torch.linalg.vector_norm(pos[:, i] - pos[:, j], dim=-1) for i, j in itertools.combinations(range(3), 2)]
    return torch.stack(dists, dim=-1).amin(dim=-1)


def multivehicle_rollout(net: nn.Module, states, times, *, dt: float, state_mean, state_var, value_scale: float,
                         velocity: float, omega_max: float, radius: float):
    """Costs ``min_k l(x_k)`` of closed-loop rollouts of the three-car system; ``(n,)`` numpy.

    Runs on the device of ``net``'s parameters (CPU or CUDA); the costs come back to the host,
    which waits for the device.

    Args:
        net: the value network (``SingleBVPNet``).
        states: ``(n, 9)`` initial states, angles wrapped.
        times: ``(K,)`` time-to-go at each step (float32).
        dt: Euler step.
        state_mean, state_var: input normalisation (``(x - mean) / var``).
        value_scale: ``value_var / value_normto`` (``dV/do``).
        velocity, omega_max, radius: the system's parameters.
    """
    device = _device_of(net)
    x = torch.from_numpy(np.array(states, np.float32)).to(device)
    n = x.shape[0]
    mean = torch.tensor(state_mean, dtype=torch.float32, device=device)
    var = torch.tensor(state_var, dtype=torch.float32, device=device)
    cost = multivehicle_target(x) - radius
    for t in np.asarray(times, np.float32):
        coords = torch.cat([torch.full((n, 1), float(t), device=device), (x - mean) / var],
                           dim=1).requires_grad_(True)
        out = net(coords)
        grad = torch.autograd.grad(out.sum(), coords)[0]
        with torch.no_grad():
            dvdx = grad[:, 1:] / var * value_scale
            u = omega_max * torch.sign(dvdx[:, 6:9])
            th = x[:, 6:9]
            vel = velocity * torch.stack([torch.cos(th), torch.sin(th)], dim=-1).reshape(n, 6)
            x = x + dt * torch.cat([vel, u], dim=1)
            x = torch.cat([x[:, :6], wrap_angle(x[:, 6:9])], dim=1)
            cost = torch.minimum(cost, multivehicle_target(x) - radius)
    return cost.cpu().numpy()


def dubins3d_rollout(net: nn.Module, states, times, *, dt: float, state_mean, state_var, value_scale: float,
                     velocity: float, omega_max: float, radius: float, avoid: bool = True):
    """Costs ``min_k l(x_k)`` of closed-loop Dubins3D rollouts, as ``multivehicle_rollout``: the
    control is ``omega_max * sign(dV/dtheta)`` (avoid; its negative for reach), ``l = norm(x, y) - R``."""
    device = _device_of(net)
    x = torch.from_numpy(np.array(states, np.float32)).to(device)
    n = x.shape[0]
    mean = torch.tensor(state_mean, dtype=torch.float32, device=device)
    var = torch.tensor(state_var, dtype=torch.float32, device=device)
    sign = 1.0 if avoid else -1.0
    cost = torch.linalg.vector_norm(x[:, :2], dim=-1) - radius
    for t in np.asarray(times, np.float32):
        coords = torch.cat([torch.full((n, 1), float(t), device=device), (x - mean) / var],
                           dim=1).requires_grad_(True)
        out = net(coords)
        grad = torch.autograd.grad(out.sum(), coords)[0]
        with torch.no_grad():
            dvdx = grad[:, 1:] / var * value_scale
            u = sign * omega_max * torch.sign(dvdx[:, 2:3])
            th = x[:, 2:3]
            x = x + dt * torch.cat([velocity * torch.cos(th), velocity * torch.sin(th), u], dim=1)
            x = torch.cat([x[:, :2], wrap_angle(x[:, 2:3])], dim=1)
            cost = torch.minimum(cost, torch.linalg.vector_norm(x[:, :2], dim=-1) - radius)
    return cost.cpu().numpy()


class Dubins3DTrainStep:
    """One Adam step of a SIREN on the dubins3d avoid HJB-VI loss (``reachjax.training.losses.pde_loss``).

    ``V = o * value_scale + value_mean``; ``dV/dt``, ``dV/dx`` by ``torch.autograd.grad`` with
    ``create_graph=True``; ``H = v (cos th p_x + sin th p_y) + w |p_th|``; loss
    ``sum |max(dV/dt - H, V - l)|``; ``loss.backward()`` then ``Adam.step()``. Runs on the
    device of ``net``'s parameters; a call returns once the step is done there.
    """

    def __init__(self, net: nn.Module, t, x, *, lr: float, state_mean, state_var, value_mean: float,
                 value_scale: float, velocity: float, omega_max: float, radius: float):
        self.net = net
        self.opt = torch.optim.Adam(net.parameters(), lr=lr)
        self.device = _device_of(net)
        self.t = torch.from_numpy(np.array(t, np.float32)).to(self.device)
        self.x = torch.from_numpy(np.array(x, np.float32)).to(self.device)
        self.mean = torch.tensor(state_mean, dtype=torch.float32, device=self.device)
        self.var = torch.tensor(state_var, dtype=torch.float32, device=self.device)
        self.value_mean, self.value_scale = value_mean, value_scale
        self.velocity, self.omega_max, self.radius = velocity, omega_max, radius

    def loss(self):
        x = self.x
        coords = torch.cat([self.t[:, None], (x - self.mean) / self.var], dim=1).requires_grad_(True)
        out = self.net(coords)[:, 0]
        grad = torch.autograd.grad(out.sum(), coords, create_graph=True)[0]
        value = out * self.value_scale + self.value_mean
        dvdt = grad[:, 0] * self.value_scale
        p = grad[:, 1:] / self.var * self.value_scale
        th = x[:, 2]
        ham = self.velocity * (torch.cos(th) * p[:, 0] + torch.sin(th) * p[:, 1]) + self.omega_max * p[:, 2].abs()
        target = torch.linalg.vector_norm(x[:, :2], dim=-1) - self.radius
        return torch.maximum(dvdt - ham, value - target).abs().sum()

    def __call__(self) -> float:
        self.opt.zero_grad(set_to_none=True)
        loss = self.loss()
        loss.backward()
        self.opt.step()
        if self.device.type == "cuda":  # the Adam update too, not only the loss
            torch.cuda.synchronize(self.device)
        return float(loss.detach())
