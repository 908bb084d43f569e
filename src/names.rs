//! One spelling per enum value: serde's. [`serde_names!`] gives an enum that (de)serializes
//! with serde `Display` and `FromStr` in the same spelling, so a CLI flag, a job parameter, a
//! query string and a stored JSON value all read and write one name, and an unknown name is
//! refused with the list of known ones.

/// Implements `Display` and `FromStr` for a fieldless enum from its serde spelling. `$what`
/// names the kind of value in the error: `unknown DPO variant "x"; use ref, ref-free or
/// regularized`.
#[macro_export]
macro_rules! serde_names {
    ($ty:ty, $what:literal) => {
        impl ::std::fmt::Display for $ty {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                match ::serde_json::to_value(self) {
                    Ok(::serde_json::Value::String(s)) => f.write_str(&s),
                    _ => Err(::std::fmt::Error),
                }
            }
        }

        impl ::std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                ::serde_json::from_value(::serde_json::Value::String(s.to_string()))
                    .map_err(|e| $crate::names::unknown($what, s, &e.to_string()))
            }
        }
    };
}

/// `unknown <what> "<s>"; use a, b or c`, the names taken from serde's message
/// (`unknown variant `x`, expected one of `a`, `b`, `c``).
pub fn unknown(what: &str, s: &str, serde_message: &str) -> String {
    let names: Vec<&str> = serde_message
        .split_once("expected")
        .map(|(_, rest)| rest.split('`').skip(1).step_by(2).collect())
        .unwrap_or_default();
    let list = match names.as_slice() {
        [] => String::new(),
        [one] => format!("; use {one}"),
        [init @ .., last] => format!("; use {} or {last}", init.join(", ")),
    };
    format!("unknown {what} {s:?}{list}")
}

#[cfg(test)]
mod tests {
    #[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(rename_all = "kebab-case")]
    enum Colour {
        DarkRed,
        Blue,
        Green,
    }
    serde_names!(Colour, "colour");

    #[test]
    fn one_spelling_both_ways_and_errors_list_the_names() {
        assert_eq!(Colour::DarkRed.to_string(), "dark-red");
        assert_eq!("dark-red".parse::<Colour>(), Ok(Colour::DarkRed));
        assert_eq!(
            "red".parse::<Colour>().unwrap_err(),
            r#"unknown colour "red"; use dark-red, blue or green"#
        );
    }
}
