//! The bundle's ARKit map against MediaPipe's 52 scores, name by name (when the bundle has a
//! map and the folder a blendshapes file).

use smirk::error::Result;
use smirk::eval::BlendshapeTable;
use smirk::io::fs;
use smirk::pipeline::Smirk;

use super::EvaluateArgs;
use crate::blendshapes::{agreement, print_agreement};

/// The map's scores and MediaPipe's, photo by photo, for the names both have.
pub(super) struct Pairs {
    table: BlendshapeTable,
    names: Vec<String>,
    /// For each of `names`: its index in the map's output and its column in the table.
    index: Vec<(usize, usize)>,
    ours: Vec<Vec<f32>>,
    theirs: Vec<Vec<f32>>,
}

impl Pairs {
    /// `None` without a map or a blendshapes file.
    pub(super) fn open(smirk: &Smirk, args: &EvaluateArgs) -> Result<Option<Self>> {
        let (Some(map), Some(path)) = (smirk.arkit_map(), &args.blendshapes) else {
            return Ok(None);
        };
        let table = BlendshapeTable::read(&fs::read(path)?, &path.display().to_string())?;
        let index: Vec<(usize, usize)> = map
            .names()
            .iter()
            .enumerate()
            .filter_map(|(k, n)| table.categories.iter().position(|c| c == n).map(|c| (k, c)))
            .collect();
        let names = index.iter().map(|&(k, _)| map.names()[k].clone()).collect();
        Ok(Some(Pairs {
            table,
            names,
            index,
            ours: vec![],
            theirs: vec![],
        }))
    }

    /// Photo `name`'s scores, where the table has the photo.
    pub(super) fn add(&mut self, name: &str, scores: Option<&Vec<f32>>) {
        if let (Some(row), Some(s)) = (self.table.rows.get(name), scores) {
            self.ours
                .push(self.index.iter().map(|&(k, _)| s[k]).collect());
            self.theirs
                .push(self.index.iter().map(|&(_, c)| row[c]).collect());
        }
    }

    /// Print the per-name table, write it as CSV when asked, and add it to `report`.
    pub(super) fn finish(self, args: &EvaluateArgs, report: &mut serde_json::Value) -> Result<()> {
        let rows = agreement(&self.names, &self.ours, &self.theirs);
        print_agreement(
            &format!(
                "ARKit map vs MediaPipe's scores ({} photos):",
                self.ours.len()
            ),
            &rows,
        );
        let mut csv = String::from("name,pearson,spearman,mae,max_reference,read\n");
        let mut json = serde_json::Map::new();
        for r in &rows {
            let f = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.4}"));
            csv.push_str(&format!(
                "{},{},{},{:.5},{:.4},{}\n",
                r.name,
                f(r.pearson),
                f(r.spearman),
                r.mae,
                r.max_reference,
                r.readable()
            ));
            json.insert(
                r.name.clone(),
                serde_json::json!({"pearson": r.pearson, "spearman": r.spearman, "mae": r.mae,
                    "max_reference": r.max_reference, "read": r.readable()}),
            );
        }
        if let Some(p) = &args.arkit_csv {
            fs::write(p, csv.as_bytes())?;
        }
        let mae = rows.iter().map(|r| r.mae).sum::<f64>() / rows.len().max(1) as f64;
        if let Some(r) = report.as_object_mut() {
            r.insert(
                "arkit".into(),
                serde_json::json!({"photos": self.ours.len(), "mae_mean": mae, "names": json}),
            );
        }
        Ok(())
    }
}
