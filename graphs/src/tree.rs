//! Parameter trees: ordered maps from dotted names (`actor.l0.w`) to leaves. The order is the
//! sorted order of names, so flattening is deterministic however a tree was built; the names are
//! the checkpoint keys. Leaves are anything: symbolic tensors, device buffers, host arrays, avals.

use std::collections::BTreeMap;

/// An ordered tree of named leaves.
#[derive(Clone, Debug, PartialEq)]
pub struct Tree<T> {
    leaves: BTreeMap<String, T>,
}

impl<T> Default for Tree<T> {
    fn default() -> Self {
        Tree { leaves: BTreeMap::new() }
    }
}

impl<T> Tree<T> {
    /// An empty tree.
    pub fn new() -> Tree<T> {
        Tree::default()
    }
    /// Insert (or replace) a leaf.
    pub fn insert(&mut self, name: impl Into<String>, leaf: T) {
        self.leaves.insert(name.into(), leaf);
    }
    /// The leaf at `name`.
    pub fn get(&self, name: &str) -> Option<&T> {
        self.leaves.get(name)
    }
    /// The leaf at `name`, or an error naming it and the tree's names.
    pub fn req(&self, name: &str) -> anyhow::Result<&T> {
        self.leaves.get(name).ok_or_else(|| {
            let names: Vec<&str> = self.names().collect();
            anyhow::anyhow!("tree has no leaf `{name}` (it has: {})", names.join(", "))
        })
    }
    /// Remove and return the leaf at `name`.
    pub fn remove(&mut self, name: &str) -> Option<T> {
        self.leaves.remove(name)
    }
    /// Number of leaves.
    pub fn len(&self) -> usize {
        self.leaves.len()
    }
    /// True when the tree has no leaves.
    pub fn is_empty(&self) -> bool {
        self.leaves.is_empty()
    }
    /// Leaf names in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.leaves.keys().map(|s| s.as_str())
    }
    /// (name, leaf) pairs in order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &T)> {
        self.leaves.iter().map(|(k, v)| (k.as_str(), v))
    }
    /// Leaves in order.
    pub fn values(&self) -> impl Iterator<Item = &T> {
        self.leaves.values()
    }
    /// Names and leaves, in order.
    pub fn flatten(self) -> (Vec<String>, Vec<T>) {
        self.leaves.into_iter().unzip()
    }
    /// Rebuild from names and leaves (inverse of `flatten`).
    pub fn unflatten(names: Vec<String>, leaves: Vec<T>) -> anyhow::Result<Tree<T>> {
        anyhow::ensure!(names.len() == leaves.len(), "unflatten: {} names but {} leaves", names.len(), leaves.len());
        let n = names.len();
        let t = Tree { leaves: names.into_iter().zip(leaves).collect() };
        anyhow::ensure!(t.len() == n, "unflatten: duplicate names");
        Ok(t)
    }
    /// Apply `f` to every leaf.
    pub fn map<U>(&self, mut f: impl FnMut(&str, &T) -> U) -> Tree<U> {
        Tree { leaves: self.leaves.iter().map(|(k, v)| (k.clone(), f(k, v))).collect() }
    }
    /// Combine two trees with the same names leaf by leaf; an error names the first mismatch.
    pub fn zip<U, V>(&self, other: &Tree<U>, mut f: impl FnMut(&str, &T, &U) -> V) -> anyhow::Result<Tree<V>> {
        if self.len() != other.len() || self.names().zip(other.names()).any(|(a, b)| a != b) {
            let a: Vec<&str> = self.names().collect();
            let b: Vec<&str> = other.names().collect();
            anyhow::bail!("trees differ in structure: [{}] vs [{}]", a.join(", "), b.join(", "));
        }
        let leaves = self.leaves.iter().zip(other.leaves.values()).map(|((k, a), b)| (k.clone(), f(k, a, b))).collect();
        Ok(Tree { leaves })
    }
    /// The same leaves with `prefix.` prepended to every name.
    pub fn prefixed(self, prefix: &str) -> Tree<T> {
        Tree { leaves: self.leaves.into_iter().map(|(k, v)| (format!("{prefix}.{k}"), v)).collect() }
    }
    /// The leaves under `prefix.`, with the prefix stripped.
    pub fn subtree(&self, prefix: &str) -> Tree<T>
    where
        T: Clone,
    {
        let p = format!("{prefix}.");
        Tree {
            leaves: self
                .leaves
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(&p).map(|s| (s.to_string(), v.clone())))
                .collect(),
        }
    }
    /// Move every leaf of `other` into self; an error names a duplicate.
    pub fn merge(&mut self, other: Tree<T>) -> anyhow::Result<()> {
        for (k, v) in other.leaves {
            anyhow::ensure!(!self.leaves.contains_key(&k), "merge: leaf `{k}` exists in both trees");
            self.leaves.insert(k, v);
        }
        Ok(())
    }
    /// Build from (name, leaf) pairs.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (String, T)>) -> Tree<T> {
        Tree { leaves: pairs.into_iter().collect() }
    }
    /// Consume into (name, leaf) pairs in order.
    pub fn into_pairs(self) -> impl Iterator<Item = (String, T)> {
        self.leaves.into_iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flatten_order_is_sorted_and_roundtrips() {
        let mut t = Tree::new();
        t.insert("critic.l1.w", 3);
        t.insert("actor.l0.b", 1);
        t.insert("actor.l0.w", 2);
        let (names, vals) = t.clone().flatten();
        assert_eq!(names, ["actor.l0.b", "actor.l0.w", "critic.l1.w"]);
        assert_eq!(vals, [1, 2, 3]);
        assert_eq!(Tree::unflatten(names, vals).unwrap(), t);
    }

    #[test]
    fn zip_rejects_other_structure_and_subtree_strips() {
        let mut a = Tree::new();
        a.insert("x.w", 1.0);
        a.insert("y.w", 2.0);
        let b = a.map(|_, v| v * 10.0);
        let s = a.zip(&b, |_, x, y| x + y).unwrap();
        assert_eq!(s.get("y.w"), Some(&22.0));
        let mut c = Tree::new();
        c.insert("x.w", 1.0);
        let err = a.zip(&c, |_, x, y| x + y).unwrap_err().to_string();
        assert!(err.contains("differ in structure"), "{err}");
        assert_eq!(a.subtree("x").names().collect::<Vec<_>>(), ["w"]);
        assert_eq!(a.clone().prefixed("p").names().next(), Some("p.x.w"));
        assert!(a.clone().merge(a.clone()).is_err());
    }
}
