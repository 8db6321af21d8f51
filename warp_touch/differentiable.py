"""The pose loss as a differentiable function of torch tensors, through Warp's tape.

``PoseLoss`` is a ``torch.autograd.Function`` around ``kernels.pose_tape.apply_twist`` followed by
``kernels.pose_loss.robust_loss`` (the estimator's robust loss per term: contact distance,
normal agreement, free space and the render-and-compare depth along observed rays), so a torch
user can optimise a pose, or learn something upstream of the contacts, with ``torch.optim``:

    from warp_touch.differentiable import LossSetup, pose_loss
    from warp_touch.pose.estimator import prepare_model

    setup, fit_points = LossSetup.from_estimator(prepare_model(vertices, faces), points, normals,
                                                 free_space=free, contact_offset=0.00155)
    twist = torch.zeros(1, 6, requires_grad=True)            # (v, w): metres, radians
    loss = pose_loss(setup, twist, pose7, fit_points, normals).sum()   # pose7 (1, 7): x y z qx qy qz qw
    loss.backward()                                          # twist.grad, and pose7.grad etc. if asked

Tensors are float32; contiguous ones on the device of ``setup`` are shared with Warp without
copies (``wp.from_torch``; the loss comes back through ``wp.to_torch``, on that device), others
are copied there first and their gradients copied back. ``pose_loss`` compiles the pose-loss modules with their adjoints on first use
(``warp_touch.kernels.enable_gradients``). See ``docs/pose.md``, "Gradients".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from warp_touch import kernels
from warp_touch.kernels import pose_loss as pose_loss_kernels
from warp_touch.kernels import pose_tape
from warp_touch.pose.estimator import PoseConfig, PoseModel, free_balls, term_scales, term_weights
from warp_touch.pose.fit import downsample_cloud


@dataclass
class LossSetup:
    """Everything of the pose loss but its differentiable inputs (arguments of
    ``kernels.pose_loss.robust_loss``).

    sdf: the model (``ObjectSDF.data``, object 0 with node normals); pivot: (3,) world point the
    twist's rotation acts about, metres; free: (M,) ``wp.vec4`` free balls (x, y, z, radius), world,
    metres; ray_origin, ray_target: (Q,) ``wp.vec3`` depth rays, world, metres; sigma: the four
    terms' scales (metres, unitless, metres, metres); weight: the four terms' weights, each already
    divided by its residual count; exact: mesh distances (True) or the grid's; max_dist: the exact
    query's radius, metres; contact_offset: the point residual's zero, metres.
    """

    sdf: object
    pivot: np.ndarray
    free: wp.array
    ray_origin: wp.array
    ray_target: wp.array
    sigma: tuple
    weight: tuple
    exact: bool = True
    max_dist: float = 0.05
    contact_offset: float = 0.0
    device: object = None

    @classmethod
    def from_estimator(cls, model: PoseModel, points, normals, free_space=None, contact_offset: float = 0.0,
                       config: PoseConfig | None = None, stage: int = -1, seed: int = 0, device=None):
        """The loss ``warp_touch.pose.estimate`` minimises in stage ``stage`` (default its last)
        for this cloud: the same downsampling, the same split of ``contact_offset`` between a move
        along the normals and the residual's zero, the same free balls, scales and weights, but
        every contact and free ball in every stage (the estimator's coarse stages take subsets),
        and no depth rays (the depth term is off by default; set ``ray_origin``, ``ray_target``
        and ``weight`` to use it).

        Returns (setup, points, normals): the setup and the contacts to pass to ``pose_loss``,
        (N', 3) float32 each (downsampled, moved along their normals).
        """
        config = config or PoseConfig()
        device = wp.get_device(device)
        points, normals = downsample_cloud(np.asarray(points, np.float64), np.asarray(normals, np.float64), seed=seed)
        points = points - config.offset_along_normal * contact_offset * normals
        free = free_balls(free_space, config.free_space_radius)
        st = config.stages[stage]
        no_rays = wp.zeros(0, dtype=wp.vec3, device=device)
        setup = cls(
            sdf=model.sdf.data,
            pivot=points.mean(axis=0),
            free=wp.array(free.astype(np.float32), dtype=wp.vec4, device=device),
            ray_origin=no_rays,
            ray_target=no_rays,
            sigma=term_scales(config, st),
            weight=term_weights(config, len(points), len(free))[:3] + (0.0,),
            exact=st.exact,
            max_dist=config.exact_max_dist,
            contact_offset=(1.0 - config.offset_along_normal) * contact_offset,
            device=device,
        )
        return setup, points.astype(np.float32), normals.astype(np.float32)


_DTYPES = (wp.spatial_vector, wp.transform, wp.vec3, wp.vec3)


class PoseLoss(torch.autograd.Function):
    """loss (H, 4) float32 = robust loss per term (``kernels.pose_loss.TERM_*``) of the poses
    ``twists`` applied to ``poses``; differentiable with respect to all four tensors.

    Inputs: twists (H, 6) xi = (v, w), linear first (metres, radians; zeros to differentiate at
    the poses themselves); poses (H, 7) x y z qx qy qz qw object-to-world; points (N, 3) contacts,
    world, metres; normals (N, 3) measured normals, world; setup a ``LossSetup``.
    """

    @staticmethod
    def forward(ctx, twists, poses, points, normals, setup):
        kernels.enable_gradients()
        device = wp.device_to_torch(wp.get_device(setup.device))
        ctx.devices = [t.device for t in (twists, poses, points, normals)]
        arrays, grads = [], []
        for tensor, dtype in zip((twists, poses, points, normals), _DTYPES):
            tensor = tensor.detach().to(device).contiguous()  # no copy when it is there already
            grad = torch.zeros_like(tensor)
            arrays.append(wp.from_torch(tensor, dtype=dtype, grad=wp.from_torch(grad, dtype=dtype)))
            grads.append(grad)
        tape = wp.Tape()
        with tape:
            moved = pose_tape.apply_twist(arrays[0], setup.pivot, arrays[1], device=setup.device)
            loss = pose_loss_kernels.robust_loss(
                setup.sdf, setup.exact, setup.max_dist, moved, arrays[2], arrays[3], setup.contact_offset, setup.free,
                setup.ray_origin, setup.ray_target, setup.sigma, setup.weight, device=setup.device,
            )
        ctx.tape, ctx.loss, ctx.arrays, ctx.grads = tape, loss, arrays, grads
        return wp.to_torch(loss, requires_grad=False)

    @staticmethod
    def backward(ctx, adj_loss):
        ctx.tape.zero()
        ctx.tape.backward(grads={ctx.loss: wp.from_torch(adj_loss.contiguous().to(torch.float32))})
        # copies: the tape's gradient buffers are zeroed again by the next backward pass
        return (*(grad.to(d, copy=True) for grad, d in zip(ctx.grads, ctx.devices)), None)


def pose_loss(setup: LossSetup, twists, poses, points, normals):
    """``PoseLoss.apply``: the robust loss per term (H, 4) of the poses (see ``PoseLoss``)."""
    return PoseLoss.apply(twists, poses, points, normals, setup)
