//! How much of the skill reward log q(s|z) (eq. 3) tells the skills apart.
//!
//! Skill learning gives skill z the reward log q(s'|z). Write it as
//! m(s) + d(s, z), with m(s) = mean_z' log q(s|z') the part every skill
//! gets alike and d the part that depends on z. Where m varies over the
//! states much more than d, every skill maximises the same m, and the
//! skills collapse onto one behaviour. These figures measure that on the
//! evaluation's states, each with the skill that visited it.

pub use cdp_shared::schema::report::SkillRewardFigures;

/// The figures of `log_q` (`[N][K]`: log q(s_i|z') for every skill z') at
/// states whose own skills are `own` (`[N]`), over `units` units; none for
/// fewer than two states or a log q that is the same everywhere.
pub fn figures(log_q: &[Vec<f64>], own: &[usize], units: usize) -> Option<SkillRewardFigures> {
    let n = log_q.len();
    if n < 2 || own.len() != n {
        return None;
    }
    let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let var_of = |v: &[f64]| {
        let m = mean_of(v);
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64
    };
    let m: Vec<f64> = log_q.iter().map(|row| mean_of(row)).collect();
    let d: Vec<f64> = log_q.iter().zip(own).zip(&m).map(|((row, &z), m)| row[z] - m).collect();
    let own_log_q: Vec<f64> = log_q.iter().zip(own).map(|(row, &z)| row[z]).collect();
    let (var_m, var_d) = (var_of(&m), var_of(&d));
    if !(var_m + var_d > 0.0) {
        return None; // a reward that is the same everywhere: no share to speak of
    }
    Some(SkillRewardFigures {
        units,
        states: n,
        recon_per_unit: -mean_of(&own_log_q) / units.max(1) as f64,
        spread_across_skills: log_q.iter().map(|row| var_of(row).sqrt()).sum::<f64>() / n as f64,
        spread_across_states: var_m.sqrt(),
        z_independent_share: var_m / (var_m + var_d),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counted by hand: two states, two skills.
    #[test]
    fn the_decomposition_by_hand() {
        // m = (-2, -6); d = (+1 for state 0 under skill 0, -1 for state 1 under skill 1).
        let log_q = vec![vec![-1.0, -3.0], vec![-5.0, -7.0]];
        let f = figures(&log_q, &[0, 1], 4).unwrap();
        assert_eq!(f.states, 2);
        assert!((f.recon_per_unit - (1.0 + 7.0) / 2.0 / 4.0).abs() < 1e-12, "{f:?}");
        assert!((f.spread_across_skills - 1.0).abs() < 1e-12);
        assert!((f.spread_across_states - 2.0).abs() < 1e-12);
        // Var m = 4, Var d = 1.
        assert!((f.z_independent_share - 0.8).abs() < 1e-12, "{f:?}");
    }

    /// A reward that is the same for every skill is all z-independent; one
    /// whose skill-mean is the same at every state is none.
    #[test]
    fn the_share_at_its_ends() {
        let same = vec![vec![-1.0, -1.0], vec![-4.0, -4.0], vec![-2.0, -2.0]];
        assert_eq!(figures(&same, &[0, 1, 0], 2).unwrap().z_independent_share, 1.0);
        let apart = vec![vec![0.0, -2.0], vec![-2.0, 0.0], vec![0.0, -2.0]];
        let f = figures(&apart, &[0, 1, 1], 2).unwrap();
        assert_eq!(f.z_independent_share, 0.0);
        assert_eq!(f.spread_across_states, 0.0);
        assert!(figures(&apart[..1], &[0], 2).is_none());
        assert!(figures(&[vec![-1.0, -1.0], vec![-1.0, -1.0]], &[0, 1], 2).is_none());
    }
}
