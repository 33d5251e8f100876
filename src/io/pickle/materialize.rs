//! The VM's arena turned into a tree of [`Value`]s.

use super::*;

/// Converts the arena into a tree, moving values out on their last use and copying shared
/// ones within a budget; cycles hit the depth limit.
pub(crate) struct Materializer<'v, 'a> {
    pub(crate) vm: &'v mut Vm<'a>,
    pub(crate) nodes_left: usize,
    pub(crate) bytes_left: usize,
}

pub(crate) const MAX_DEPTH: usize = 200;

impl Materializer<'_, '_> {
    pub(crate) fn value(&mut self, id: usize, depth: usize, moving: bool) -> Result<Value> {
        if depth > MAX_DEPTH {
            return Err(err("nesting too deep (or a cyclic object)"));
        }
        self.nodes_left = self
            .nodes_left
            .checked_sub(1)
            .ok_or_else(|| err("too many objects once shared ones are copied out"))?;
        // A node is moved out on the last of its parents' visits, if that parent was moved too;
        // visits below a copied node copy as well and do not count.
        let last = moving && {
            let refs = &mut self.vm.refs[id];
            *refs = refs.saturating_sub(1);
            *refs == 0
        };
        let d = depth + 1;
        if let Node::Leaf(v) = &mut self.vm.nodes[id] {
            if last {
                return Ok(std::mem::replace(v, Value::None));
            }
            let size = match v {
                Value::Str(s) => s.len(),
                Value::Bytes(b) | Value::BigInt(b) => b.len(),
                _ => 0,
            };
            self.bytes_left = self
                .bytes_left
                .checked_sub(size)
                .ok_or_else(|| err("shared str/bytes copied out past twice the input and 4 MiB"))?;
            return Ok(v.clone());
        }
        let seq = |m: &mut Self, ids: Vec<usize>| -> Result<Vec<Value>> {
            ids.into_iter().map(|i| m.value(i, d, last)).collect()
        };
        // Only indices are cloned here: leaves were handled above.
        Ok(match self.vm.nodes[id].clone() {
            Node::Leaf(_) => unreachable!("handled above"),
            Node::Tuple(ids) => Value::Tuple(seq(self, ids)?),
            Node::List(ids) => Value::List(seq(self, ids)?),
            Node::Set(ids) => Value::Set(seq(self, ids)?),
            Node::Dict(kv) => Value::Dict(self.pairs(kv, d, last)?),
            Node::Pers(i) => Value::PersistentId(Box::new(self.value(i, d, last)?)),
            Node::Obj {
                callable,
                args,
                kwargs,
                state,
                list,
                dict,
            } => Value::Object(Box::new(Object {
                callable: self.value(callable, d, last)?,
                args: self.value(args, d, last)?,
                kwargs: kwargs.map(|k| self.value(k, d, last)).transpose()?,
                state: state.map(|s| self.value(s, d, last)).transpose()?,
                list_items: seq(self, list)?,
                dict_items: self.pairs(dict, d, last)?,
            })),
        })
    }

    pub(crate) fn pairs(
        &mut self,
        kv: Vec<(usize, usize)>,
        d: usize,
        moving: bool,
    ) -> Result<Vec<(Value, Value)>> {
        kv.into_iter()
            .map(|(k, v)| Ok((self.value(k, d, moving)?, self.value(v, d, moving)?)))
            .collect()
    }
}
