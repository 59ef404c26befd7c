//! The processor a run was timed on, for the report.
//!
//! Times per query mean little without it: on the same queries the fast path's median was
//! 2.03 ms in `eval/` (54e3950, 2026-12-24, on a host a session of that day named `znver3`) and
//! 3.27-3.40 ms at d89be42, whose fast path is faster per query, on the family-23 model-1 EPYC of
//! 2026-12-25 (`znver1`, 8 MiB of L3); the compute-bound branch and bound moved much less. So
//! REPORT.md names the processor.

use std::path::Path;

/// A one-line description of this machine's processor (Linux: `/proc/cpuinfo` and the cache
/// sizes in sysfs), or `None` where those files cannot be read.
pub fn describe() -> Option<String> {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let last_level_cache = ["index3", "index2"].iter().find_map(|index| {
        let dir = Path::new("/sys/devices/system/cpu/cpu0/cache").join(index);
        let size = std::fs::read_to_string(dir.join("size")).ok()?;
        let level = std::fs::read_to_string(dir.join("level")).ok()?;
        Some(format!("L{} {}", level.trim(), size.trim()))
    });
    from_cpuinfo(&cpuinfo, last_level_cache.as_deref())
}

/// The description from the text of `/proc/cpuinfo` and the last-level cache (`"L3 8192K"`):
/// the model name, the x86 family and model numbers where given (they tell processor generations
/// apart where the name does not, as "AMD EPYC" under KVM), the logical CPUs and the cache.
/// `None` when the text names no processor.
pub fn from_cpuinfo(cpuinfo: &str, last_level_cache: Option<&str>) -> Option<String> {
    let field = |key: &str| {
        cpuinfo.lines().find_map(|line| {
            let (name, value) = line.split_once(':')?;
            (name.trim() == key).then(|| value.trim().to_string())
        })
    };
    let logical = cpuinfo
        .lines()
        .filter(|line| {
            line.split_once(':')
                .is_some_and(|(k, _)| k.trim() == "processor")
        })
        .count();
    let name = field("model name").or_else(|| field("Hardware"))?;
    let mut text = name;
    if let (Some(family), Some(model)) = (field("cpu family"), field("model")) {
        text.push_str(&format!(" (family {family}, model {model})"));
    }
    if logical > 0 {
        let plural = if logical == 1 { "" } else { "s" };
        text.push_str(&format!(", {logical} logical CPU{plural}"));
    }
    if let Some(cache) = last_level_cache {
        text.push_str(&format!(", {cache}"));
    }
    Some(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    const KVM_EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\n\
        model\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2\n\n\
        processor\t: 1\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n\
        model name\t: AMD EPYC\nflags\t\t: fpu sse2\n";

    #[test]
    fn names_the_model_family_cpus_and_cache() {
        assert_eq!(
            from_cpuinfo(KVM_EPYC, Some("L3 8192K")).as_deref(),
            Some("AMD EPYC (family 23, model 1), 2 logical CPUs, L3 8192K")
        );
    }

    #[test]
    fn goes_without_what_is_missing_and_names_nothing_from_no_processor() {
        let arm = "processor\t: 0\nBogoMIPS\t: 48.00\nHardware\t: BCM2835\n";
        assert_eq!(
            from_cpuinfo(arm, None).as_deref(),
            Some("BCM2835, 1 logical CPU")
        );
        assert_eq!(from_cpuinfo("", Some("L3 1K")), None);
        assert_eq!(from_cpuinfo("garbage without fields", None), None);
    }
}
