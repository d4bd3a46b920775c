"""docs/layout.md lists exactly the modules of vgmae_jax/."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def documented_modules(text):
  """{'vgmae_jax/pkg/module.py', ...} from the page's sections: a heading
  '## `vgmae_jax/pkg/`' and bullets '- `module.py`: ...' under it."""
  modules, package = set(), None
  for line in text.splitlines():
    heading = re.match(r'## `(vgmae_jax/[\w/]*)`', line)
    if heading:
      package = heading.group(1)
      continue
    if line.startswith('## '):
      package = None
    bullet = re.match(r'- `(\w+\.py)`', line)
    if bullet and package:
      modules.add(package + bullet.group(1))
  return modules


def package_modules():
  """Every .py under vgmae_jax/ but the packages' __init__.py files."""
  found = set()
  for folder, _, files in os.walk(os.path.join(ROOT, 'vgmae_jax')):
    if '__pycache__' in folder:
      continue
    for name in files:
      if name.endswith('.py') and name != '__init__.py':
        found.add(os.path.relpath(os.path.join(folder, name), ROOT))
  return found


def test_layout_page_matches_the_tree():
  """Catches a module added, moved or deleted without the layout page
  following (or a page entry for a module that does not exist)."""
  with open(os.path.join(ROOT, 'docs', 'layout.md')) as f:
    listed = documented_modules(f.read())
  actual = package_modules()
  assert len(actual) > 50, actual  # the walk found the package
  assert sorted(listed - actual) == [], 'listed but missing in the tree'
  assert sorted(actual - listed) == [], 'in the tree but not listed'


def test_parser_sees_a_missing_module():
  """Catches a parser that accepts anything (e.g. reading no bullets)."""
  text = '## `vgmae_jax/render/`\n- `camera.py`: x\n## Outside\n- `a.py`: y\n'
  assert documented_modules(text) == {'vgmae_jax/render/camera.py'}


def test_every_docs_link_resolves():
  """Catches a page moved or renamed while the README, another page, a
  notebook or a docstring still points at the old path."""
  pattern = re.compile(r'docs/[\w/.-]*\.(?:md|png)')
  missing = []
  for folder in ('', 'docs', 'docs/log', 'notebooks', 'vgmae_jax', 'configs',
                 'benchmarks', 'launch', 'tests'):
    for path_folder, _, files in os.walk(os.path.join(ROOT, folder)):
      if folder == '' and path_folder != ROOT:
        break
      for name in files:
        if not name.endswith(('.md', '.py', '.ipynb', '.sh')):
          continue
        path = os.path.join(path_folder, name)
        with open(path) as f:
          for link in pattern.findall(f.read()):
            if not os.path.exists(os.path.join(ROOT, link)):
              missing.append(f'{os.path.relpath(path, ROOT)}: {link}')
  assert missing == []
