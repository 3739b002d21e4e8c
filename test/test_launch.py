"""
The launch files, read as text: no launch or launch_ros wheel exists here to run them.

Each file is parsed with ast (never executed): a launch file names its executable and
parameter file, and slam_py.ros.launch_description, which all of them call, is checked for
what slam_toolbox's launch files declare and start: the arguments and defaults, a
LifecycleNode of an executable slam_py installs, named slam_toolbox in the root namespace,
the parameters it passes, and the configure and activate events. test_node.py drives a
running node through the same change-state calls those events make.
"""

import ast

from conftest import CONFIG_DIR, ROOT
import pytest

LAUNCH_DIR = ROOT / 'launch'
FILES = {'online_async_launch.py': ('async_slam_toolbox_node', 'mapper_params_online_async.yaml'),
         'online_sync_launch.py': ('sync_slam_toolbox_node', 'mapper_params_online_sync.yaml'),
         'offline_launch.py': ('sync_slam_toolbox_node', 'mapper_params_offline.yaml'),
         'localization_launch.py': ('localization_slam_toolbox_node',
                                    'mapper_params_localization.yaml')}
ARGUMENTS = {'autostart': 'true', 'use_lifecycle_manager': 'false', 'use_sim_time': 'true'}


def calls(tree, name):
    """Return every call of name (a plain or dotted callee ending in name) in the tree."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            callee = node.func.attr if isinstance(node.func, ast.Attribute) else \
                getattr(node.func, 'id', None)
            if callee == name:
                found.append(node)
    return found


def keywords(call):
    return {k.arg: k.value for k in call.keywords}


def constants(tree):
    """Return the module-level NAME = 'literal' assignments."""
    return {t.id: node.value.value for node in tree.body if isinstance(node, ast.Assign)
            for t in node.targets if isinstance(t, ast.Name)
            and isinstance(node.value, ast.Constant)}


def literal(node, names):
    """Return a string literal, or the module constant it names."""
    return names[node.id] if isinstance(node, ast.Name) else ast.literal_eval(node)


def entry_points():
    """Return the console scripts setup.py installs (read with ast)."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    (setup,) = calls(tree, 'setup')
    points = ast.literal_eval(keywords(setup)['entry_points'])
    return {line.split('=')[0].strip() for line in points['console_scripts']}


BUILDER = ROOT / 'slam_py' / 'ros' / 'launch_description.py'


@pytest.mark.parametrize('filename', sorted(FILES))
def test_launch_file(filename):
    """Each launch file builds slam_toolbox's description for its executable and YAML."""
    executable, params_file = FILES[filename]
    tree = ast.parse((LAUNCH_DIR / filename).read_text(), filename)
    assert [f.name for f in tree.body if isinstance(f, ast.FunctionDef)] == [
        'generate_launch_description']
    imports = [n for n in tree.body if isinstance(n, ast.ImportFrom)]
    assert [(n.module, [a.name for a in n.names]) for n in imports] == [
        ('slam_py.ros.launch_description', ['slam_toolbox_launch'])]
    (call,) = calls(tree, 'slam_toolbox_launch')
    assert [ast.literal_eval(a) for a in call.args] == [executable, params_file]
    assert executable in entry_points()
    assert (CONFIG_DIR / params_file).exists()


def test_launch_description():
    """Arguments, node, parameters and events are slam_toolbox's, for the given executable."""
    tree = ast.parse(BUILDER.read_text(), str(BUILDER))
    names = constants(tree)
    (builder,) = [f for f in tree.body if isinstance(f, ast.FunctionDef)]
    assert builder.name == 'slam_toolbox_launch'
    assert [a.arg for a in builder.args.args] == ['executable', 'params_file']
    declared = {}
    for call in calls(tree, 'DeclareLaunchArgument'):
        declared[literal(call.args[0], names)] = keywords(call)['default_value']
    assert set(declared) == set(ARGUMENTS) | {'slam_params_file'}
    for name, default in ARGUMENTS.items():
        assert literal(declared[name], names) == default, name
    default_file = declared['slam_params_file']
    assert [ast.unparse(a) for a in default_file.args[1:]] == ["'config'", 'params_file']
    assert ast.unparse(default_file.args[0]) == "get_package_share_directory('slam_py')"
    (node,) = calls(tree, 'LifecycleNode')
    args = keywords(node)
    assert literal(args['package'], names) == 'slam_py'
    assert ast.unparse(args['executable']) == 'executable'
    assert literal(args['name'], names) == 'slam_toolbox'
    assert literal(args['namespace'], names) == ''
    file_arg, overrides = args['parameters'].elts
    assert ast.unparse(file_arg) == 'slam_params_file'
    passed = {ast.literal_eval(k): ast.unparse(v) for k, v in zip(overrides.keys,
                                                                  overrides.values)}
    assert passed == {'use_lifecycle_manager': 'use_lifecycle_manager',
                      'use_sim_time': 'use_sim_time', 'autostart': 'False'}
    transitions = [ast.unparse(keywords(c)['transition_id']) for c in calls(tree, 'ChangeState')]
    assert transitions == ['Transition.TRANSITION_CONFIGURE', 'Transition.TRANSITION_ACTIVATE']
    (handler,) = calls(tree, 'OnStateTransition')
    states = keywords(handler)
    assert (literal(states['start_state'], names), literal(states['goal_state'], names)) == (
        'configuring', 'inactive')
    for event in calls(tree, 'EmitEvent')[:1] + calls(tree, 'RegisterEventHandler'):
        condition = ast.unparse(keywords(event)['condition'])
        assert condition in ('driven',), condition
    assert 'AndSubstitution(autostart, NotSubstitution(use_lifecycle_manager))' in \
        ast.unparse(tree)


def test_setup_installs_every_launch_file():
    """setup.py puts launch/*_launch.py into share/slam_py/launch, and only those exist."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    (setup,) = calls(tree, 'setup')
    entries = {ast.unparse(t.elts[0]): ast.unparse(t.elts[1])
               for t in keywords(setup)['data_files'].elts}
    assert entries["'share/' + package_name + '/launch'"] == "glob('launch/*_launch.py')"
    assert sorted(p.name for p in LAUNCH_DIR.glob('*_launch.py')) == sorted(FILES)
