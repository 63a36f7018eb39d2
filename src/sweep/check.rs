//! What a `plan.json` read back must hold (`Plan::read`): a hand-edited or damaged plan is
//! refused, naming the row and what is wrong, before any of its runs is touched.

use super::{fnv1a, listed_changes, run_name, Plan, PlannedRun};
use anyhow::{bail, Result};
use std::path::Path;

/// Every row numbered in order, under a plain and unique run name, showing what its config
/// trains, and the plan's id that of its rows; `path` is the plan file, for the messages.
pub(super) fn rows_hold_what_they_say(plan: &Plan, path: &Path) -> Result<()> {
    let mut names = std::collections::HashSet::new();
    for (i, r) in plan.runs.iter().enumerate() {
        if r.index != i {
            bail!("{}: row {i} has index {} (the rows must be numbered 0, 1, ... in order)", path.display(), r.index);
        }
        // A run's directory is `runs_root/NAME`: a name with a separator, `..` or nothing would
        // put it elsewhere (or make the root a run); two rows of one name would share one.
        let plain = !matches!(r.name.as_str(), "" | "." | "..")
            && !r.name.chars().any(|c| c == '/' || c == '\\' || c.is_control());
        if !plain {
            bail!(
                "{}: row {i} has the run name {:?}, which is no plain directory name (no `/`, not `..`, not empty)",
                path.display(),
                r.name
            );
        }
        if !names.insert(r.name.as_str()) {
            bail!(
                "{}: rows share the run name {:?} (row {i} and an earlier one): each row is a run of its own",
                path.display(),
                r.name
            );
        }
        // What the row shows must be what its config trains.
        let shown = [
            ("algo", r.algo.name().to_string(), r.config.algo.name().to_string()),
            ("env", r.env.clone(), r.config.env.clone()),
            ("seeds", format!("{:?}", r.seeds), format!("{:?}", r.config.seeds)),
            ("steps", r.steps.to_string(), r.config.steps.to_string()),
        ];
        if let Some((field, row, config)) = shown.iter().find(|(_, a, b)| a != b) {
            bail!("{}: row {i} says {field} {row} but its config trains {field} {config}: the plan was edited; write it again with `moderate sweep plan`", path.display());
        }
        // The name and the changes it lists are its config's, so that a renamed row cannot
        // point at another run's directory, nor show changes its config does not make.
        let derived = run_name(&r.config);
        if r.name != derived {
            bail!("{}: row {i} has the run name {:?}, but its config's run name is {derived:?}: the plan was edited; write it again with `moderate sweep plan`", path.display(), r.name);
        }
        let changes = listed_changes(&r.config);
        if r.changes != changes {
            bail!("{}: row {i} lists the changes {:?}, but its config makes {changes:?}: the plan was edited; write it again with `moderate sweep plan`", path.display(), r.changes);
        }
    }
    let id = plan_id(&plan.runs);
    if plan.id != id {
        bail!("{}: its id {} is not the id of its rows ({id}): the rows were edited; write the plan again with `moderate sweep plan`", path.display(), plan.id);
    }
    Ok(())
}

/// A plan's id: the hash of its rows' names and steps, in order.
pub(super) fn plan_id(runs: &[PlannedRun]) -> String {
    let text: String = runs.iter().map(|r| format!("{} {}\n", r.name, r.steps)).collect();
    format!("{:016x}", fnv1a(text.as_bytes()))
}
