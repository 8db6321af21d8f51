"""The privileged information teacher (``warp_touch.teacher``): its planning worlds predict the
move the env then makes, it takes the most informative action, and it refuses what it cannot
plan for. ``information_logdet`` itself is tested against finite differences in
``tests/test_budget_nbt.py``."""

import numpy as np
import pytest

from warp_touch.env import TouchEnv
from warp_touch.errors import InputError
from warp_touch.holder import HolderConfig
from warp_touch.objects import load_object
from warp_touch.teacher import InformationTeacher, information_logdet, object_radius


def test_the_teacher_predicts_the_move_it_takes_and_takes_the_most_informative_one():
    objects = [load_object("box"), load_object("cylinder")]
    env = TouchEnv(objects, 3, seed=5)
    env.reset()
    teacher = InformationTeacher(env)
    for _ in range(4):
        action = teacher.act()
        taught = teacher.taught
        assert taught.any()
        np.testing.assert_array_equal(action[taught], teacher.value[taught].argmax(axis=1))
        env.step(action, auto_reset=False)
        for w in range(env.num_worlds):
            if not taught[w]:
                continue
            c = env.contacts(w)
            obj = objects[int(env.model.object_index.numpy()[w])]
            # the information of the contacts the env now holds is what the teacher predicted for its action
            real = information_logdet(c["points"], c["normals"], env.object_pose_matrix(w)[:3, 3], object_radius(obj))
            assert real == pytest.approx(teacher.value[w, action[w]], abs=1e-3), (w, action[w])
    env.close()


def test_the_teacher_refuses_a_holder_and_worlds_that_change_objects():
    with pytest.raises(InputError, match="without a holder"):
        InformationTeacher(TouchEnv([load_object("box")], 1, seed=0, holder=HolderConfig(mode="naive")))
    env = TouchEnv([load_object("box"), load_object("sphere")], 2, seed=0)
    env.reset()
    teacher = InformationTeacher(env)
    env.assign_objects(np.array([0]), np.array([1]))
    with pytest.raises(InputError, match="changed objects"):
        teacher.act()
    env.close()
